//! The Slurm runner against a real Slurm: a one-machine cluster (Debian's slurm-wlm and
//! munge) started by `contrib/slurm/local-cluster.sh` in a scratch folder and stopped
//! when the test ends, however it ends. `./test.sh` installs the packages when missing.

mod common;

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
    let data = common::capture_sim_small(dir.path());
    let whole = dir.path().join("whole.field");
    let o = process(&cluster, &data, &[], &whole);
    assert!(o.status.success(), "{}", said(&o));

    let sharded = dir.path().join("sharded.field");
    let o = process(&cluster, &data, &["--slurm", "4", "--wait"], &sharded);
    assert!(o.status.success(), "{}", said(&o));
    assert!(said(&o).contains("Slurm job array") && said(&o).contains("merged from 4 shard(s)"), "{}", said(&o));
    assert!(std::fs::read(&sharded).unwrap() == std::fs::read(&whole).unwrap(), "the Slurm-sharded field differs from the unsharded one");
    let parts = dir.path().join("sharded.field.parts");
    assert!((1..=4).all(|i| parts.join(format!("part-{i}.field")).is_file()));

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
