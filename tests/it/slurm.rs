//! The Slurm runner against a real Slurm: a one-machine cluster (Debian's slurm-wlm and
//! munge) started by `contrib/slurm/local-cluster.sh` in a scratch folder and stopped
//! when the test ends, however it ends. `./test.sh` installs the packages when missing.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{reflectrig_with, said};

/// The running cluster; stopped on drop.
struct Cluster {
    scratch: tempfile::TempDir,
    conf: String,
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("contrib/slurm/local-cluster.sh")
}

/// A port nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Cluster {
    fn start() -> Cluster {
        let scratch = tempfile::tempdir().unwrap();
        let out = Command::new(script())
            .args(["start", scratch.path().to_str().unwrap()])
            .env("SLURMCTLD_PORT", free_port().to_string())
            .env("SLURMD_PORT", free_port().to_string())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let conf = stdout.lines().find_map(|l| l.strip_prefix("SLURM_CONF=")).map(str::to_string);
        let cluster = Cluster { scratch, conf: conf.unwrap_or_default() };
        assert!(
            out.status.success() && !cluster.conf.is_empty(),
            "the local Slurm cluster did not start (run ./test.sh, which installs slurm-wlm): {}",
            said(&out)
        );
        cluster
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(script()).args(["stop", self.scratch.path().to_str().unwrap()]).status();
    }
}

fn process(cluster: &Cluster, data: &Path, extra: &[&str], out: &Path) -> std::process::Output {
    let mut args = vec!["process", data.to_str().unwrap(), "--method", "mba", "--basis", "cdf97", "--threshold", "0.002", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    reflectrig_with(&args, &[("SLURM_CONF", &cluster.conf)])
}

#[test]
fn a_slurm_job_array_of_four_shards_and_its_merge_write_the_unsharded_field_and_a_failed_shard_is_named() {
    let cluster = Cluster::start();
    let dir = tempfile::tempdir().unwrap();
    // Its own copy: a sample of it is cut below.
    let data = common::copy_of_sim_small(dir.path());
    let whole = dir.path().join("whole.field");
    let o = process(&cluster, &data, &[], &whole);
    assert!(o.status.success(), "{}", said(&o));

    // A submission Slurm refuses leaves nothing that would refuse the next one: the
    // parts folder held only the scripts, and refused every later run under the name.
    let sharded = dir.path().join("sharded.field");
    let o = process(&cluster, &data, &["--slurm", "4", "--partition", "nosuch"], &sharded);
    assert!(!o.status.success() && said(&o).contains("nosuch"), "{}", said(&o));
    assert!(!dir.path().join("sharded.field.parts").exists(), "{}", said(&o));
    let o = process(&cluster, &data, &["--slurm", "4", "--wait"], &sharded);
    assert!(o.status.success(), "{}", said(&o));
    assert!(said(&o).contains("Slurm job array") && said(&o).contains("merged from 4 shard(s)"), "{}", said(&o));
    // Before it waits, it says that a signal would end the waiting and not the jobs.
    assert!(said(&o).contains("not the jobs (`scancel "), "{}", said(&o));
    assert!(std::fs::read(&sharded).unwrap() == std::fs::read(&whole).unwrap(), "the Slurm-sharded field differs from the unsharded one");
    let parts = dir.path().join("sharded.field.parts");
    assert!((1..=4).all(|i| parts.join(format!("part-{i}.field")).is_file()));

    // The template, by hand: three array tasks, then the merge.
    let by_hand = dir.path().join("by-hand.field");
    let o = Command::new("sbatch")
        .args(["--wait", "--array=1-3", "--output", dir.path().join("hand-%a.out").to_str().unwrap()])
        .arg(format!("--export=ALL,DATASET={},FIELD={},REFLECTRIG={}", data.display(), by_hand.display(), common::reflectrig_bin().display()))
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("contrib/slurm/process.sbatch"))
        .env("SLURM_CONF", &cluster.conf)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", said(&o));
    let hand_parts: Vec<String> = (1..=3).map(|i| dir.path().join(format!("by-hand.field.parts/part-{i}.field")).display().to_string()).collect();
    let mut args = vec!["field", "merge"];
    args.extend(hand_parts.iter().map(String::as_str));
    args.extend(["--out", by_hand.to_str().unwrap()]);
    let o = common::reflectrig(&args);
    assert!(o.status.success(), "{}", said(&o));
    assert!(std::fs::read(&by_hand).unwrap() == std::fs::read(&whole).unwrap(), "the template's merged field differs from the unsharded one");

    // A sample cut to a third: the shards that read its rows fail; the merge never runs,
    // and the failure names a failed shard and its log, which names the file.
    let victim = data.join("samples/0003.exr");
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() / 3]).unwrap();
    let failed = dir.path().join("failed.field");
    let o = process(&cluster, &data, &["--slurm", "2", "--wait"], &failed);
    assert!(!o.status.success(), "{}", said(&o));
    assert!(said(&o).contains("(shard ") && said(&o).contains("failed"), "{}", said(&o));
    assert!(!failed.exists());
    let log = PathBuf::from(said(&o).split("its log: ").nth(1).expect("the log's path").trim());
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("samples/0003.exr"), "{}: {text}", log.display());
}

#[test]
fn a_daemon_capture_with_the_slurm_runner_reports_its_job_ids_and_the_cluster_writes_the_field() {
    use reflectrig::daemon::client::request;
    use serde_json::json;
    use std::time::{Duration, Instant};
    let cluster = Cluster::start();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("rig.toml");
    std::fs::write(&config, common::sim_small().replace("[processing]\n", "[processing]\nrunner = \"slurm\"\nshards = 2\n")).unwrap();
    let o = common::reflectrig(&["check-config", config.to_str().unwrap()]);
    assert!(o.status.success() && said(&o).contains("on Slurm as 2 shard(s)"), "{}", said(&o));
    let socket = dir.path().join("d.sock");
    let mut daemon = Command::new(common::reflectrig_bin())
        .args(["daemon", "--socket"])
        .arg(&socket)
        .env("SLURM_CONF", &cluster.conf)
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(10), "the daemon did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    let data = dir.path().join("dataset");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let status = runtime.block_on(async {
        let (code, body) = request(&socket, "POST", "/sessions", Some(json!({"config": config, "out": data, "dry_run": true}))).await.unwrap();
        assert_eq!(code, 201, "{body}");
        loop {
            let (_, status) = request(&socket, "GET", "/sessions/current", None).await.unwrap();
            if status["processing"]["state"] == "submitted" || status["processing"]["state"] == "failed" {
                return status;
            }
            assert!(t0.elapsed() < Duration::from_secs(120), "no hand-off: {status}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(daemon.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
    daemon.wait().unwrap();
    let processing = &status["processing"];
    assert_eq!(processing["state"], "submitted", "{status}");
    assert!(processing["array_job"].as_str().is_some_and(|j| !j.is_empty()) && processing["merge_job"].as_str().is_some_and(|j| !j.is_empty()), "{status}");
    let field = PathBuf::from(processing["field"].as_str().unwrap());
    assert_eq!(field, dir.path().join("dataset.field"));
    while !field.exists() {
        assert!(t0.elapsed() < Duration::from_secs(300), "the cluster wrote no field");
        std::thread::sleep(Duration::from_millis(200));
    }
    let whole = dir.path().join("whole.field");
    let o = process(&cluster, &data, &[], &whole);
    assert!(o.status.success(), "{}", said(&o));
    assert!(std::fs::read(&field).unwrap() == std::fs::read(&whole).unwrap(), "the hand-off's field differs from an unsharded run's");
}

/// When Slurm took the shards' job array but refused their merge, the shards would have
/// run on with nothing to join them. The array is cancelled, and the error says so and
/// names the parts folder to remove. Slurm is the real one; only the second `sbatch` is
/// made to fail, by a wrapper ahead of it on PATH that also holds the first submission
/// (`--hold`), so that the array is still pending when it is cancelled.
#[test]
fn a_merge_that_slurm_refuses_cancels_the_shards_job_array_and_names_the_parts_folder() {
    use std::os::unix::fs::PermissionsExt;
    let cluster = Cluster::start();
    let dir = tempfile::tempdir().unwrap();
    let real = String::from_utf8(Command::new("sh").args(["-c", "command -v sbatch"]).output().unwrap().stdout).unwrap().trim().to_string();
    assert!(!real.is_empty(), "sbatch is not on PATH");
    let bin = dir.path().join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let calls = dir.path().join("calls");
    let wrapper = bin.join("sbatch");
    std::fs::write(
        &wrapper,
        format!(
            "#!/bin/sh\necho x >> '{calls}'\nif [ \"$(wc -l < '{calls}')\" -ge 2 ]; then\n  echo 'sbatch: error: Batch job submission failed: injected by the test' >&2\n  exit 1\nfi\nexec '{real}' --hold \"$@\"\n",
            calls = calls.display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755)).unwrap();
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    let out = dir.path().join("refused.field");
    let data = common::sim_small_dataset();
    let args = ["process", data.to_str().unwrap(), "--threshold", "0.002", "--slurm", "2", "--out", out.to_str().unwrap()];
    let o = reflectrig_with(&args, &[("SLURM_CONF", &cluster.conf), ("PATH", &path)]);
    assert!(!o.status.success(), "{}", said(&o));
    let parts = dir.path().join("refused.field.parts");
    let text = said(&o);
    assert!(text.contains("now cancelled, but their merge was refused") && text.contains("injected by the test"), "{text}");
    assert!(text.contains(&format!("remove {} before running again", parts.display())), "{text}");
    let array = text.split("as job array ").nth(1).and_then(|s| s.split(',').next()).expect("the array's id").trim().to_string();
    // The array is cancelled, every task of it, before any ran.
    let show = Command::new("scontrol").args(["show", "job", "-o", &array]).env("SLURM_CONF", &cluster.conf).output().unwrap();
    let shown = String::from_utf8_lossy(&show.stdout);
    assert!(
        !shown.trim().is_empty() && shown.lines().all(|l| l.contains("JobState=CANCELLED")),
        "job array {array}: {shown}{}",
        String::from_utf8_lossy(&show.stderr)
    );
    assert!(!out.exists() && !parts.join("part-1.field").exists(), "{}", said(&o));
    // The folder it names refuses the next run until it is removed.
    let o = reflectrig_with(&args, &[("SLURM_CONF", &cluster.conf)]);
    assert!(!o.status.success() && said(&o).contains("exists (the parts of an earlier run?)"), "{}", said(&o));
}
