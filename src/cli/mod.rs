//! The `reflectrig` command line (the binary's side; the library has no clap): argument
//! definitions, their translation into the jobs' typed specs, progress bars, and the
//! formatting of the jobs' reports. Subcommands whose capability has not been built yet
//! say so and exit with status 2; none of them pretends to work.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};
use reflectrig::field::file::Precision;
use reflectrig::field::Rule;
use reflectrig::jobs::eval::{Methods, Subset};
use reflectrig::jobs::process::Shard;
use reflectrig::jobs::{JobError, ProgressSink};
use reflectrig::recon::Method;
use reflectrig::relight::LightSpec;
use reflectrig::wavelet::Kernel;
use reflectrig_core::sphere::LatLong;

pub mod capture;
pub mod check_config;
pub mod logging;
pub mod report;

/// The first of SIGINT, SIGTERM and, with `hangup`, SIGHUP to come: its name and number.
/// Never, where they cannot be listened to. Once listened to, a signal no longer takes
/// its default action, for the rest of the process.
pub async fn first_signal(hangup: bool) -> (&'static str, i32) {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut int), Ok(mut term)) = (signal(SignalKind::interrupt()), signal(SignalKind::terminate())) else {
        return std::future::pending().await;
    };
    let mut hup = if hangup { signal(SignalKind::hangup()).ok() } else { None };
    let hung_up = async {
        match &mut hup {
            Some(hup) => hup.recv().await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = int.recv() => ("SIGINT", 2),
        _ = term.recv() => ("SIGTERM", 15),
        _ = hung_up => ("SIGHUP", 1),
    }
}

#[derive(Debug, Parser)]
#[command(name = "reflectrig", version, about = "Image-based-relighting rig: capture, reconstruct, compress, relight")]
pub struct Cli {
    /// How log lines look: `human` for a terminal, `json` for machines.
    #[arg(long, value_enum, default_value_t = LogFormat::Human, global = true)]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

impl Cli {
    /// Parses the process's arguments, exiting with clap's message on an error. A value
    /// that is a negative number (`--denoise -1`, `--target -0.5`) is taken as the
    /// option's value, so that the option's own check says what range it takes, rather
    /// than as an unknown flag `-1`.
    pub fn parse_args() -> Cli {
        let matches = accept_negative_numbers(<Cli as clap::CommandFactory>::command()).get_matches();
        <Cli as clap::FromArgMatches>::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
    }
}

/// Every option that takes a value, in `command` and its subcommands, accepts a negative
/// number as that value.
fn accept_negative_numbers(command: clap::Command) -> clap::Command {
    command.mut_args(|arg| if arg.get_action().takes_values() { arg.allow_negative_numbers(true) } else { arg }).mut_subcommands(accept_negative_numbers)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Human,
    Json,
}

/// A progress bar on a terminal's stderr (`{pos}/{len} unit, ETA`), hidden elsewhere,
/// for the long processing jobs.
pub struct Bar(indicatif::ProgressBar);

impl Bar {
    pub fn new() -> Bar {
        Bar(indicatif::ProgressBar::hidden())
    }
}

impl ProgressSink for Bar {
    fn start(&self, total: u64, unit: &'static str) {
        use std::io::IsTerminal;
        self.0.set_length(total);
        self.0.set_position(0);
        if std::io::stderr().is_terminal() {
            self.0.set_style(
                indicatif::ProgressStyle::with_template(&format!("{{spinner}} {{msg:12}} [{{bar:30}}] {{pos}}/{{len}} {unit}, ETA {{eta}}"))
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            self.0.set_draw_target(indicatif::ProgressDrawTarget::stderr());
            self.0.enable_steady_tick(std::time::Duration::from_millis(200));
        }
    }

    fn message(&self, message: &str) {
        self.0.set_message(message.to_string());
    }

    fn step(&self) {
        self.0.inc(1);
    }

    fn advance(&self, n: u64) {
        self.0.inc(n);
    }

    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the whole chain on the simulated rig and print where the results are.
    Demo {
        /// Where to put the results (default: a fresh folder under ./reflectrig-demo).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Validate a rig config and summarise it, without touching any hardware.
    CheckConfig {
        /// The rig config TOML.
        file: PathBuf,
    },
    /// Run a capture session (`--dry-run` on the simulator, `--resume DIR` to continue one).
    Capture {
        /// The rig config (when resuming, the dataset's own by default).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The new dataset's folder.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the interrupted capture in this folder.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Capture on the simulated rig, started in-process on pseudo-terminals.
        #[arg(long)]
        dry_run: bool,
        /// When resuming, check every written sample's sha256, not just its size.
        #[arg(long)]
        verify: bool,
    },
    /// Serve the control API (HTTP/JSON) over a Unix socket.
    Daemon {
        /// The socket (default: $REFLECTRIG_SOCKET, $XDG_RUNTIME_DIR/reflectrig.sock, /tmp/reflectrig-UID.sock).
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Show the daemon's current session.
    Status {
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Pause the daemon's session (lights off between samples).
    Pause {
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Resume the daemon's paused session.
    Resume {
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Abort the daemon's session (lights off, dataset left resumable).
    Abort {
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Switch every light of a rig's brace off: for when a crash, a SIGKILL or a power cut
    /// of the controller left one on.
    LightsOff {
        /// The rig config, or a dataset folder (the config its manifest holds).
        rig: PathBuf,
    },
    /// Build a dataset from images and an `.lp` light file of another rig.
    Import {
        /// The `.lp` file: the image count, then `filename x y z` per image (paths relative
        /// to the file; EXR or 16-bit PNG/TIFF, taken as linear).
        #[arg(long)]
        lp: PathBuf,
        /// The new dataset's folder (must not hold a dataset).
        #[arg(long)]
        out: PathBuf,
    },
    /// Reconstruct and compress a dataset into a field file (in place, one part of it, or on a Slurm cluster).
    Process(ProcessArgs),
    /// Work on field files: `merge` joins the parts of a sharded run.
    Field {
        #[command(subcommand)]
        command: FieldCommand,
    },
    /// Relight a field under new lighting.
    Relight(RelightArgs),
    /// Serve a page on 127.0.0.1 that relights a field in the browser (WebGL2), or, with
    /// --daemon, shows and steers the daemon's capture.
    View(ViewArgs),
    /// Measure reconstruction error (E_avg) per method and pixel class.
    Eval(EvalArgs),
    /// Draw reconstructed reflectance functions of chosen pixels.
    Inspect(InspectArgs),
    /// Export a dataset to the RTI tools: .ptm, .rti (HSH), the web format, or an .lp folder.
    Export(ExportArgs),
    /// Rebuild every sample from the RAW files a capture kept (`[capture] keep_raw`), check
    /// each against the journal, and write back any that are missing or damaged.
    Remerge {
        /// The dataset.
        dataset: PathBuf,
    },
    /// Measure the lights from a capture of a mirror sphere (and a grey target): their
    /// directions, irradiances and colours, for `[rig] calibration`.
    Calibrate {
        /// A capture of the calibration scene (see rig-configs/sim-calibration.toml).
        dataset: PathBuf,
        /// The mirror sphere: `auto` (found from the highlights), or X,Y,R in pixels.
        #[arg(long, default_value = "auto")]
        mirror_sphere: reflectrig::jobs::calibrate::SphereSpec,
        /// A matte grey target, X,Y,W,H in pixels: each light's irradiance and colour.
        #[arg(long)]
        grey_target: Option<reflectrig::calibrate::grey_target::Target>,
        /// The calibration file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Run a study and print (or write) what it measured.
    Study {
        #[command(subcommand)]
        study: Study,
    },
}

#[derive(Debug, Subcommand)]
pub enum Study {
    /// Time saved and HDR error of adaptive bracketing against the full bracket.
    Bracketing {
        /// A simulated rig config.
        #[arg(long, default_value = "rig-configs/sim-small.toml")]
        config: PathBuf,
        /// Study every N-th direction of the plan.
        #[arg(long, default_value_t = 10)]
        every: usize,
    },
    /// Compression: errors, sizes and relighting time per basis and selection rule.
    Compression(CompressionArgs),
    /// The whole chain, capture subset × method × basis × rule: speed, bytes, capture
    /// time and accuracy side by side, with the Pareto fronts.
    Tradeoff(TradeoffArgs),
    /// `--method auto` against `--method mba`, each through `process`: time, bytes and
    /// pixels per model, E_avg, and the relit sliver against the ground truth.
    Auto(AutoArgs),
    /// Specular lobes (`process --lobes`) against none and against the plain sum of the
    /// samples: the relit sliver's L2, H1 and jitter per pixel class, against the simulator's
    /// ground truth.
    Lobes(LobesArgs),
}

#[derive(Debug, Args)]
pub struct LobesArgs {
    /// A dry-run capture of a simulated rig.
    pub dataset: PathBuf,
    /// The reconstruction of the smooth part (as for eval).
    #[arg(long, default_value = "mba")]
    pub method: Method,
    #[command(flatten)]
    pub sliver: SliverArgs,
    #[arg(long)]
    pub out: PathBuf,
}

impl LobesArgs {
    pub fn spec(&self) -> reflectrig::jobs::study::lobes::LobesSpec {
        reflectrig::jobs::study::lobes::LobesSpec {
            dataset: self.dataset.clone(),
            method: self.method,
            frames: self.sliver.frames,
            width_deg: self.sliver.width,
            chunk_pixels: reflectrig::jobs::study::CHUNK_PIXELS,
            out: self.out.clone(),
        }
    }
}

/// Which wavelet coefficients each pixel keeps: the K largest, or the fewest under a
/// relative L2 error (0.2 % when neither is given).
#[derive(Debug, Args)]
pub struct RuleArgs {
    /// Keep the K largest coefficients per pixel.
    #[arg(long, conflicts_with = "threshold")]
    pub coeffs: Option<usize>,
    /// Keep per pixel the fewest that hold the relative L2 error under T (a fraction: 0.002 is 0.2 %) [default: 0.002].
    #[arg(long)]
    pub threshold: Option<f64>,
}

impl RuleArgs {
    /// The threshold when neither option is given.
    const DEFAULT_THRESHOLD: f64 = 0.002;

    pub fn rule(&self) -> Result<Rule, reflectrig::field::RuleError> {
        let threshold = if self.coeffs.is_none() { Some(self.threshold.unwrap_or(Self::DEFAULT_THRESHOLD)) } else { None };
        Rule::from_options(self.coeffs, threshold, LatLong::RIG.len())
    }
}

#[derive(Debug, Args)]
pub struct AutoArgs {
    pub dataset: PathBuf,
    /// `auto`'s targets, comma-separated, one run each: how much (relative) a pixel's
    /// held-out error may grow for fewer levels.
    #[arg(long, value_delimiter = ',', default_value = "0.02")]
    pub targets: Vec<f64>,
    /// The wavelet basis of the full-depth pixels.
    #[arg(long, default_value = "cdf97")]
    pub basis: Kernel,
    #[command(flatten)]
    pub rule: RuleArgs,
    #[command(flatten)]
    pub sliver: SliverArgs,
    #[arg(long)]
    pub out: PathBuf,
}

impl AutoArgs {
    pub fn spec(&self) -> Result<reflectrig::jobs::study::auto::AutoSpec, JobError> {
        Ok(reflectrig::jobs::study::auto::AutoSpec {
            dataset: self.dataset.clone(),
            targets: self.targets.clone(),
            basis: self.basis,
            rule: self.rule.rule().map_err(invalid)?,
            frames: self.sliver.frames,
            width_deg: self.sliver.width,
            out: self.out.clone(),
        })
    }
}

#[derive(Debug, Subcommand)]
pub enum FieldCommand {
    /// Join the partial fields of a `process --shard` run into the field an unsharded run writes.
    Merge {
        /// The parts, in any order.
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        /// The whole field to write.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, Args)]
pub struct ProcessArgs {
    pub dataset: PathBuf,
    /// The reconstruction method (as for eval); `auto` models each pixel only as deep as
    /// its held-out samples call for.
    #[arg(long, default_value = "mba")]
    pub method: Method,
    /// With --method auto: how much (relative) a pixel's held-out error may grow for fewer
    /// MBA levels [default: 0.02].
    #[arg(long)]
    pub target: Option<f64>,
    /// The wavelet basis: haar, legall53 or cdf97.
    #[arg(long, default_value = "cdf97")]
    pub basis: Kernel,
    #[command(flatten)]
    pub rule: RuleArgs,
    /// Drop first every coefficient within S times the noise the samples put in it (estimated per pixel), then apply the rule to the rest.
    #[arg(long, value_name = "S")]
    pub denoise: Option<f64>,
    /// Fit a specular lobe (GGX, its own centre, width and colour) where a pixel's samples show a highlight narrower than the rig resolves, take it off before reconstruction, and store it in the field (version 6), so that relighting moves highlights continuously.
    #[arg(long)]
    pub lobes: bool,
    /// Value precision in the file: f16, f32, or q9 (a third smaller than f16, about 0.3 % off a relit frame; see the README).
    #[arg(long, default_value = "f16")]
    pub precision: Precision,
    /// Process only the I-th of N contiguous parts of the image (I/N, 1-based) into a partial
    /// field, or `slurm` for this Slurm array task's part; `reflectrig field merge` joins the parts.
    #[arg(long, conflicts_with = "slurm")]
    pub shard: Option<String>,
    /// Submit the run to Slurm as N shards (a job array) and a merge that depends on them; parts and logs go to OUT.parts/.
    #[arg(long, value_name = "N")]
    pub slurm: Option<usize>,
    /// With --slurm: the partition (default: the cluster's).
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// With --slurm: each job's time limit, in Slurm's syntax (e.g. 2:00:00).
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// With --slurm: wait for the jobs and report how they ended.
    #[arg(long, requires = "slurm")]
    pub wait: bool,
    /// Memory for one band of samples, in MB (the samples are read band by band; the rest of a run takes a few hundred MB more at most).
    #[arg(long, default_value_t = (reflectrig::dataset::read::BAND_BUDGET >> 20) as u64, value_parser = clap::value_parser!(u64).range(1..=1 << 20))]
    pub band_mb: u64,
    /// The field file to write.
    #[arg(long)]
    pub out: PathBuf,
}

impl ProcessArgs {
    pub fn spec(&self) -> Result<reflectrig::jobs::process::ProcessSpec, JobError> {
        Ok(reflectrig::jobs::process::ProcessSpec {
            dataset: self.dataset.clone(),
            method: with_target(self.method, self.target)?,
            basis: self.basis,
            rule: self.rule.rule().map_err(invalid)?,
            precision: self.precision,
            denoise: match self.denoise {
                Some(s) if !(s.is_finite() && s > 0.0 && s <= 100.0) => {
                    return Err(JobError::Invalid(format!(
                        "--denoise {s:?}: give S, the noise levels a coefficient must stand out by, above 0 and at most 100 (2 is usual)"
                    )))
                }
                s => s,
            },
            lobes: self.lobes.then_some(reflectrig::recon::lobe::Rule::DEFAULT),
            shard: match self.shard.as_deref() {
                None => None,
                Some("slurm") => Some(Shard::from_slurm(|k| std::env::var(k).ok()).map_err(invalid)?),
                Some(s) => Some(s.parse::<Shard>().map_err(invalid)?),
            },
            band_budget: (self.band_mb as usize) << 20,
            out: self.out.clone(),
        })
    }
}

#[derive(Debug, Args)]
pub struct RelightArgs {
    /// A field file written by `process`.
    pub field: PathBuf,
    /// dir:THETA:PHI, sliver:AZIMUTH:WIDTH, sliver-anim:FRAMES:WIDTH or env:FILE.exr[:ROTATION] (degrees).
    #[arg(long)]
    pub light: LightSpec,
    /// Where the frames go: frame_NNNN.exr (linear) and frame_NNNN.png (tone-mapped).
    #[arg(long)]
    pub out: PathBuf,
    /// The relative L2 error the lighting cut may add to a frame, as estimated (a fraction;
    /// 0 keeps every coefficient the lighting and the field share, which is exact).
    #[arg(long, default_value_t = reflectrig::jobs::relight::DEFAULT_CUT, value_parser = cut_error, conflicts_with = "exact")]
    pub cut: f64,
    /// Relight every pixel's every kept coefficient, the whole field in memory: the
    /// reference the cut is measured against.
    #[arg(long)]
    pub exact: bool,
    /// Replace the frames an earlier relight left in --out (refused otherwise, since the
    /// folder would mix two relights' frames).
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["field", "daemon"])))]
pub struct ViewArgs {
    /// A field file written by `process`.
    pub field: Option<PathBuf>,
    /// The port on 127.0.0.1 (0: any free one).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// A folder of lat-long .exr environment maps to light the field with.
    #[arg(long, conflicts_with = "daemon")]
    pub env_maps: Option<PathBuf>,
    /// Show the daemon's capture instead, from its socket (default: as `daemon`'s).
    #[arg(long, num_args = 0..=1, value_name = "SOCKET")]
    pub daemon: Option<Option<PathBuf>>,
}

fn cut_error(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(e) if (0.0..1.0).contains(&e) => Ok(e),
        _ => Err(format!("`{s}`: a fraction from 0 to below 1 (0.001 is 0.1 %)")),
    }
}

impl RelightArgs {
    pub fn spec(&self) -> reflectrig::jobs::relight::RelightSpec {
        use reflectrig::jobs::relight::{RelightSpec, Relighting};
        let relighting = if self.exact { Relighting::Exact } else { Relighting::Cut(self.cut) };
        RelightSpec { field: self.field.clone(), light: self.light.clone(), out: self.out.clone(), relighting, force: self.force }
    }
}

/// How `eval` prints its report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Table,
    Json,
    Csv,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The dataset (a capture's folder, or one made by `import`).
    pub dataset: PathBuf,
    /// Methods, comma-separated, or `all`: zoh, linear, idw (32 nearest), idw<K>, idw-all,
    /// ptm, sh<BANDS> (1–25), wavelet53, wavelet97, mba.
    #[arg(long, default_value = "all")]
    pub methods: Methods,
    /// The samples to reconstruct from: `320` (the rig's regular subset: every other
    /// azimuth and elevation), `all`, or `every:K` (every K-th sample, for irregular sets).
    #[arg(long, default_value = "320")]
    pub subset: Subset,
    #[arg(long, value_enum, default_value_t = Format::Table)]
    pub format: Format,
    /// Where to write the bar chart (default: `<DATASET>-e_avg.png` beside the dataset).
    #[arg(long)]
    pub chart: Option<PathBuf>,
    /// Also each method with specular lobes (`METHOD+lobes`), fitted to the subset as
    /// `process --lobes` fits them.
    #[arg(long)]
    pub lobes: bool,
}

impl EvalArgs {
    pub fn spec(&self) -> reflectrig::jobs::eval::EvalSpec {
        reflectrig::jobs::eval::EvalSpec {
            dataset: self.dataset.clone(),
            methods: self.methods.clone(),
            subset: self.subset,
            chart: self.chart.clone(),
            lobes: self.lobes,
        }
    }
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// The dataset whose pixels are drawn.
    #[arg(required_unless_present = "model_map")]
    pub dataset: Option<PathBuf>,
    /// A pixel to draw, as X,Y (repeat for more).
    #[arg(long = "pixel", required_unless_present = "model_map", value_parser = parse_pixel, allow_hyphen_values = true)]
    pub pixels: Vec<(usize, usize)>,
    /// Instead: a PNG (--out) of the model each pixel of this field keeps (black: none;
    /// blue to red: MBA stopped after 1 to 8 levels, as `process --method auto` keeps it;
    /// white: the full depth's wavelet coefficients).
    #[arg(long, value_name = "FIELD", conflicts_with_all = ["dataset", "pixels"])]
    pub model_map: Option<PathBuf>,
    /// Methods, comma-separated, or `all`.
    #[arg(long, default_value = "all")]
    pub methods: Methods,
    /// The samples to reconstruct from (as for eval).
    #[arg(long, default_value = "all")]
    pub subset: Subset,
    /// Draw luminance in false colour instead of the pixel's own colour.
    #[arg(long)]
    pub false_colour: bool,
    /// Also fit each pixel's specular lobes (as `process --lobes`) and draw, beside each
    /// method, METHOD+lobes: its reconstruction of the samples without the lobes plus the
    /// lobes, each lobe's half height outlined and its centre crossed in magenta; the fits
    /// go to lobes.csv.
    #[arg(long)]
    pub lobes: bool,
    /// The folder the drawings go to (each pixel's disk per method, and
    /// contact-sheet.png); with --model-map, the PNG file.
    #[arg(long)]
    pub out: PathBuf,
}

impl InspectArgs {
    pub fn spec(&self) -> reflectrig::jobs::eval::InspectSpec {
        reflectrig::jobs::eval::InspectSpec {
            dataset: self.dataset.clone().unwrap_or_default(),
            pixels: self.pixels.clone(),
            methods: self.methods.clone(),
            subset: self.subset,
            false_colour: self.false_colour,
            lobes: self.lobes.then_some(reflectrig::recon::lobe::Rule::DEFAULT),
            out: self.out.clone(),
        }
    }
}

/// `method` with `--target`'s value, which only `auto` takes.
fn with_target(method: Method, target: Option<f64>) -> Result<Method, JobError> {
    match (method, target) {
        (m, None) => Ok(m),
        (Method::Auto { .. }, Some(t)) => format!("auto:{t}")
            .parse::<Method>()
            .map_err(|_| JobError::Invalid(format!("--target {t:?}: a fraction from 0 to 10 (0.02 lets the held-out error grow by 2 %)"))),
        (m, Some(_)) => Err(JobError::Invalid(format!("--target is for --method auto, not {m}"))),
    }
}

/// An option's own check failed: bad input, which the binary answers with exit status 2.
fn invalid(e: impl std::fmt::Display) -> JobError {
    JobError::Invalid(e.to_string())
}

fn parse_pixel(s: &str) -> Result<(usize, usize), String> {
    let (x, y) = s.split_once(',').ok_or_else(|| format!("a pixel is X,Y, got `{s}`"))?;
    let p = |v: &str| v.trim().parse::<usize>().map_err(|_| format!("a pixel is X,Y with whole numbers, got `{s}`"));
    Ok((p(x)?, p(y)?))
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A dataset (a capture, or one made by `import`).
    pub dataset: PathBuf,
    /// ptm: PTM 1.2 RGB (RTIViewer). rti: universal RTI, HSH (RTIViewer 1.1). web: relight's
    /// and OpenLIME's info.json and JPEG planes (a folder). lp: an .lp file and the
    /// samples' images, for other fitters (a folder).
    #[arg(long, default_value = "ptm")]
    pub format: reflectrig::jobs::export::Format,
    /// HSH terms: 4 or 9 for rti (default 9); 9 for web with --basis hsh.
    #[arg(long)]
    pub terms: Option<usize>,
    /// The web folder's basis: hsh (default) or ptm.
    #[arg(long)]
    pub basis: Option<reflectrig::jobs::export::WebBasis>,
    /// Also tile each web plane as a deep-zoom pyramid (.dzi), for big images.
    #[arg(long)]
    pub tiles: bool,
    /// Only these samples: `320` (the rig's regular subset), `every:K` or `all` (default).
    /// relight's .lp reader takes at most 1000 lights.
    #[arg(long)]
    pub subset: Option<Subset>,
    /// The lp folder's images: exr (linear f32, default), png16 (linear, white at the
    /// exposure) or jpg (sRGB).
    #[arg(long)]
    pub images: Option<reflectrig::export::lp::Images>,
    /// The radiance per unit irradiance shown as white (default: the 99.5th percentile
    /// of the object's samples).
    #[arg(long)]
    pub exposure: Option<f64>,
    /// Replace a non-empty output folder (web, lp).
    #[arg(long)]
    pub force: bool,
    /// The file (ptm, rti) or folder (web, lp) to write.
    #[arg(long)]
    pub out: PathBuf,
}

impl ExportArgs {
    pub fn spec(&self) -> reflectrig::jobs::export::ExportSpec {
        reflectrig::jobs::export::ExportSpec {
            dataset: self.dataset.clone(),
            format: self.format,
            exposure: self.exposure,
            terms: self.terms,
            basis: self.basis,
            tiles: self.tiles,
            subset: self.subset,
            images: self.images,
            force: self.force,
            out: self.out.clone(),
        }
    }
}

/// The rotating sliver the studies relight.
#[derive(Debug, Args)]
pub struct SliverArgs {
    /// Frames of the rotating sliver.
    #[arg(long, default_value_t = 32)]
    pub frames: usize,
    /// The sliver's width in degrees.
    #[arg(long, default_value_t = 11.25)]
    pub width: f64,
}

#[derive(Debug, Args)]
pub struct TradeoffArgs {
    pub dataset: PathBuf,
    /// The captures to compare, as subsets of the dataset's samples, comma-separated: all,
    /// steps:K (every light at every K-th step), regular (every other step and light) and
    /// every:K [default: all,steps:2,regular,every:4; of an import, which has no turntable
    /// steps, all,every:4].
    #[arg(long)]
    pub captures: Option<reflectrig::jobs::study::tradeoff::Captures>,
    /// The methods (as for eval; `all` for every one).
    #[arg(long, default_value = "all")]
    pub methods: String,
    /// The wavelet bases.
    #[arg(long, value_delimiter = ',', default_value = "haar,legall53,cdf97")]
    pub bases: Vec<Kernel>,
    /// The selection rules: threshold:T and coeffs:K.
    #[arg(long, value_delimiter = ',', default_value = "threshold:0.002,threshold:0.01,coeffs:256")]
    pub rules: Vec<String>,
    #[command(flatten)]
    pub sliver: SliverArgs,
    /// Also each method with specular lobes (`METHOD+lobes`), as `process --lobes` does.
    #[arg(long)]
    pub lobes: bool,
    #[arg(long)]
    pub out: PathBuf,
}

impl TradeoffArgs {
    pub fn spec(&self) -> Result<reflectrig::jobs::study::tradeoff::TradeoffSpec, String> {
        let cells = reflectrig_core::sphere::LatLong::RIG.len();
        Ok(reflectrig::jobs::study::tradeoff::TradeoffSpec {
            dataset: self.dataset.clone(),
            captures: self.captures.clone().unwrap_or(reflectrig::jobs::study::tradeoff::Captures::Default),
            methods: Method::parse_list(&self.methods).map_err(|e| format!("--methods: {e}"))?,
            bases: self.bases.clone(),
            rules: self
                .rules
                .iter()
                .map(|r| reflectrig::jobs::study::tradeoff::parse_rule(r, cells))
                .collect::<Result<_, _>>()
                .map_err(|e| format!("--rules: {e}"))?,
            frames: self.sliver.frames,
            width_deg: self.sliver.width,
            lobes: self.lobes,
            chunk_pixels: reflectrig::jobs::study::CHUNK_PIXELS,
            out: self.out.clone(),
        })
    }
}

#[derive(Debug, Args)]
pub struct CompressionArgs {
    pub dataset: PathBuf,
    /// The reconstruction to compress (as for eval).
    #[arg(long, default_value = "mba")]
    pub method: Method,
    #[command(flatten)]
    pub sliver: SliverArgs,
    #[arg(long)]
    pub out: PathBuf,
}

impl CompressionArgs {
    pub fn spec(&self) -> reflectrig::jobs::study::compression::CompressionSpec {
        reflectrig::jobs::study::compression::CompressionSpec {
            dataset: self.dataset.clone(),
            method: self.method,
            frames: self.sliver.frames,
            width_deg: self.sliver.width,
            out: self.out.clone(),
        }
    }
}
