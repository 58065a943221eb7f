//! The Slurm runner of `process`: the shards as one job array and the merge as a job that
//! depends on it (`sbatch --array`, `--dependency=afterok`), submitted with Slurm's own
//! `sbatch`; [`wait`] follows both with `scontrol` and says which task failed, with its log.
//!
//! The jobs run this same program with the same arguments as an unsharded run (the
//! dataset path as given, from the folder the submission was made in), so the merged
//! field is byte-identical to what `process` would write in place. Their scripts and logs
//! stay in `<OUT>.parts/` beside the field, with the parts.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use super::process::ProcessSpec;
use crate::field::Rule;

/// What to submit.
#[derive(Debug, Clone)]
pub struct SlurmSpec {
    /// The run to shard (its `shard` is ignored).
    pub process: ProcessSpec,
    /// Array tasks, one shard each.
    pub shards: usize,
    /// `--partition`, when not the cluster's default.
    pub partition: Option<String>,
    /// `--time` of each job (Slurm's syntax: `MM`, `HH:MM:SS`, `D-HH`, …).
    pub time: Option<String>,
    /// The reflectrig program the jobs run: this one, unless a test says otherwise.
    pub program: PathBuf,
}

/// What was submitted.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Submitted {
    pub array_job: String,
    pub merge_job: String,
    /// Where the parts, scripts and logs are.
    pub parts: PathBuf,
    pub out: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    /// Zero shards, or more than Slurm's array size limit allows.
    #[error("--slurm {0}: give between 1 and 1000 shards")]
    Shards(usize),
    /// A Slurm command is not installed here.
    #[error("`{program}` was not found: this machine is not a Slurm submit host (install Slurm's client, e.g. Debian's slurm-client, or run `reflectrig process` without --slurm)")]
    NotInstalled { program: &'static str },
    /// Slurm refused or failed a command.
    #[error("`{command}` failed: {stderr}")]
    Command { command: String, stderr: String },
    /// The parts folder of an earlier run is still there.
    #[error("{}: exists (the parts of an earlier run?); remove it, or write the field under another name", path.display())]
    PartsExist { path: PathBuf },
    /// The scripts could not be written.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// The shards were submitted, and then their merge was refused; the shards' job array
    /// was cancelled.
    #[error("the shards went to Slurm as job array {array_job}, now cancelled, but their merge was refused: {source}; remove {} before running again", parts.display())]
    MergeRefused { array_job: String, parts: PathBuf, source: Box<SlurmError> },
    /// A job of the run failed.
    #[error("Slurm job {job} {state}; its log: {}", log.display())]
    Failed { job: String, state: String, log: PathBuf },
    /// The method cannot be named on a command line as it is.
    #[error("method {0} cannot be passed to the jobs")]
    Method(String),
}

/// `'text'` for sh, whatever the text holds.
fn quote(text: &str) -> String {
    format!("'{}'", text.replace('\'', r"'\''"))
}

pub(super) fn quote_path(p: &Path) -> String {
    quote(&p.display().to_string())
}

/// The folder of a sharded run's parts, scripts and logs: `<OUT>.parts` beside the field.
pub fn parts_folder(out: &Path) -> PathBuf {
    super::beside(out, ".parts")
}

/// The part file of shard `index`.
pub fn part_file(parts: &Path, index: usize) -> PathBuf {
    parts.join(format!("part-{index}.field"))
}

/// The `process` arguments of the run (without `--shard` and `--out`), quoted for sh.
pub(super) fn process_arguments(spec: &ProcessSpec) -> Result<String, SlurmError> {
    let method = spec.method.to_string();
    if method.parse::<crate::recon::Method>().ok() != Some(spec.method) {
        return Err(SlurmError::Method(method));
    }
    let rule = match spec.rule {
        Rule::Coeffs(k) => format!("--coeffs {k}"),
        Rule::Threshold(t) => format!("--threshold {t}"),
    };
    let denoise = spec.denoise.map(|s| format!(" --denoise {s}")).unwrap_or_default();
    // Only the default rule is on the command line; another would not reach the shards.
    let lobes = match spec.lobes {
        None => "",
        Some(r) if r == crate::recon::lobe::Rule::DEFAULT => " --lobes",
        Some(_) => return Err(SlurmError::Method("lobes by a rule other than --lobes's".into())),
    };
    Ok(format!(
        "process {} --method {} --basis {} {rule}{denoise}{lobes} --precision {} --band-mb {}",
        quote_path(&spec.dataset),
        quote(&method),
        spec.basis,
        spec.precision,
        (spec.band_budget >> 20).max(1)
    ))
}

/// The job array's script: one shard per task, chosen by Slurm's own task variables.
pub fn array_script(spec: &SlurmSpec, parts: &Path) -> Result<String, SlurmError> {
    let mut s = String::from("#!/bin/sh\n#SBATCH --job-name=reflectrig-process\n");
    s += &format!("#SBATCH --array=1-{}\n#SBATCH --output={}/slurm-%A_%a.out\n", spec.shards, parts.display());
    s += &options(spec);
    s += &format!(
        "exec {} {} --shard slurm --out {}/part-\"$SLURM_ARRAY_TASK_ID\".field\n",
        quote_path(&spec.program),
        process_arguments(&spec.process)?,
        quote_path(parts)
    );
    Ok(s)
}

/// The merge job's script: every part, in order, into the field.
pub fn merge_script(spec: &SlurmSpec, parts: &Path) -> String {
    let mut s = String::from("#!/bin/sh\n#SBATCH --job-name=reflectrig-merge\n");
    s += &format!("#SBATCH --output={}/slurm-merge-%j.out\n", parts.display());
    s += &options(spec);
    let files: Vec<String> = (1..=spec.shards).map(|i| quote_path(&part_file(parts, i))).collect();
    s += &format!("exec {} field merge {} --out {}\n", quote_path(&spec.program), files.join(" "), quote_path(&spec.process.out));
    s
}

fn options(spec: &SlurmSpec) -> String {
    let mut s = String::new();
    if let Some(p) = &spec.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(t) = &spec.time {
        s += &format!("#SBATCH --time={t}\n");
    }
    s
}

fn run(program: &'static str, args: &[&str]) -> Result<String, SlurmError> {
    let out = Command::new(program).args(args).output().map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => SlurmError::NotInstalled { program },
        _ => SlurmError::Command { command: program.into(), stderr: e.to_string() },
    })?;
    if !out.status.success() {
        return Err(SlurmError::Command { command: format!("{program} {}", args.join(" ")), stderr: String::from_utf8_lossy(&out.stderr).trim().to_string() });
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// `sbatch --parsable` prints `ID` or `ID;CLUSTER`.
fn job_id(parsable: &str) -> String {
    parsable.split(';').next().unwrap_or_default().trim().to_string()
}

/// Submits the shards and the merge; returns their job ids.
pub fn submit(spec: &SlurmSpec) -> Result<Submitted, SlurmError> {
    if !(1..=1000).contains(&spec.shards) {
        return Err(SlurmError::Shards(spec.shards));
    }
    let parts = parts_folder(&spec.process.out);
    if parts.exists() {
        return Err(SlurmError::PartsExist { path: parts });
    }
    let array = array_script(spec, &parts)?;
    let merge = merge_script(spec, &parts);
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SlurmError::Io { path, source }
    };
    std::fs::create_dir_all(&parts).map_err(io(&parts))?;
    let (array_path, merge_path) = (parts.join("process.sbatch"), parts.join("merge.sbatch"));
    std::fs::write(&array_path, array).map_err(io(&array_path))?;
    std::fs::write(&merge_path, merge).map_err(io(&merge_path))?;
    let here = std::env::current_dir().map_err(io(Path::new(".")))?;
    let chdir = format!("--chdir={}", here.display());
    let array_job = match run("sbatch", &["--parsable", &chdir, &array_path.display().to_string()]) {
        Ok(out) => job_id(&out),
        Err(e) => {
            // Nothing was submitted: the folder holds only the two scripts, and left in
            // place it would refuse the next run (a partition or time limit corrected).
            let _ = std::fs::remove_dir_all(&parts);
            return Err(e);
        }
    };
    let dependency = format!("--dependency=afterok:{array_job}");
    let merge_job = match run("sbatch", &["--parsable", &chdir, &dependency, &merge_path.display().to_string()]) {
        Ok(out) => job_id(&out),
        Err(e) => {
            // Shards without their merge would only fill the cluster.
            let _ = run("scancel", &[&array_job]);
            return Err(SlurmError::MergeRefused { array_job, parts, source: Box::new(e) });
        }
    };
    tracing::info!("submitted {} shard(s) as Slurm job array {array_job} and the merge as job {merge_job}", spec.shards);
    Ok(Submitted { array_job, merge_job, parts, out: spec.process.out.clone() })
}

/// One job's `KEY=VALUE` fields as `scontrol show job -o` prints them, per line (an array
/// prints one line per task).
fn job_lines(job: &str) -> Result<Vec<Vec<(String, String)>>, SlurmError> {
    let text = match run("scontrol", &["show", "job", "-o", job]) {
        Ok(t) => t,
        // Finished jobs are forgotten after MinJobAge.
        Err(SlurmError::Command { stderr, .. }) if stderr.contains("Invalid job id") => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    Ok(text.lines().map(|l| l.split_whitespace().filter_map(|kv| kv.split_once('=')).map(|(k, v)| (k.to_string(), v.to_string())).collect()).collect())
}

fn field<'a>(line: &'a [(String, String)], key: &str) -> &'a str {
    line.iter().find(|(k, _)| k == key).map_or("", |(_, v)| v.as_str())
}

/// Waits until the merge has written the field, or a job failed (then the failed task's
/// state and log, and the merge is cancelled).
pub fn wait(submitted: &Submitted, poll: Duration) -> Result<(), SlurmError> {
    loop {
        let merge = job_lines(&submitted.merge_job)?;
        let Some(line) = merge.first() else {
            // Forgotten: it ran long ago; the field says whether it succeeded.
            return if submitted.out.is_file() { Ok(()) } else { Err(failed(&submitted.merge_job, "is gone without writing the field", submitted)) };
        };
        let (state, reason) = (field(line, "JobState"), field(line, "Reason"));
        match state {
            "COMPLETED" => return Ok(()),
            "PENDING" if reason == "DependencyNeverSatisfied" => {
                let _ = run("scancel", &[&submitted.merge_job]);
                for task in job_lines(&submitted.array_job)? {
                    let s = field(&task, "JobState");
                    if s != "COMPLETED" && s != "PENDING" && s != "RUNNING" {
                        let id = field(&task, "ArrayTaskId");
                        let log = submitted.parts.join(format!("slurm-{}_{id}.out", submitted.array_job));
                        return Err(SlurmError::Failed { job: format!("{}_{id} (shard {id})", submitted.array_job), state: s.to_lowercase(), log });
                    }
                }
                return Err(failed(&submitted.array_job, "failed", submitted));
            }
            "PENDING" | "RUNNING" | "CONFIGURING" | "COMPLETING" | "SUSPENDED" | "REQUEUED" => std::thread::sleep(poll),
            other => return Err(failed(&submitted.merge_job, &other.to_lowercase(), submitted)),
        }
    }
}

fn failed(job: &str, state: &str, submitted: &Submitted) -> SlurmError {
    let log = if job == submitted.merge_job { submitted.parts.join(format!("slurm-merge-{job}.out")) } else { submitted.parts.clone() };
    SlurmError::Failed { job: job.to_string(), state: state.to_string(), log }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scripts_quote_paths_and_pass_the_run_exactly() {
        let spec = SlurmSpec {
            process: ProcessSpec {
                dataset: PathBuf::from("data/it's here"),
                method: crate::recon::Method::Mba,
                basis: crate::wavelet::Kernel::Cdf97,
                rule: Rule::Threshold(0.002),
                precision: crate::field::file::Precision::F16,
                denoise: None,
                lobes: None,
                shard: None,
                band_budget: 64 << 20,
                out: PathBuf::from("out.field"),
            },
            shards: 4,
            partition: Some("main".into()),
            time: Some("1:00:00".into()),
            program: PathBuf::from("/bin/reflectrig"),
        };
        let parts = parts_folder(&spec.process.out);
        let array = array_script(&spec, &parts).unwrap();
        assert!(array.contains("#SBATCH --array=1-4\n"), "{array}");
        assert!(array.contains("#SBATCH --partition=main\n#SBATCH --time=1:00:00\n"), "{array}");
        assert!(
            array.contains(
                "exec '/bin/reflectrig' process 'data/it'\\''s here' --method 'mba' --basis cdf97 --threshold 0.002 --precision f16 --band-mb 64 --shard slurm"
            ),
            "{array}"
        );
        let merge = merge_script(&spec, &parts);
        assert!(merge.contains("field merge 'out.field.parts/part-1.field' 'out.field.parts/part-2.field' 'out.field.parts/part-3.field' 'out.field.parts/part-4.field' --out 'out.field'"), "{merge}");
        assert_eq!(job_id("1234;cluster\n"), "1234");
    }
}
