//! The `reflectrig` command line: argument definitions and the dispatch to each
//! subcommand. Subcommands whose capability has not been built yet say so and exit with
//! status 2; none of them pretends to work.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

pub mod capture;
pub mod check_config;
pub mod eval;
pub mod export;
pub mod field;
pub mod logging;
pub mod study;

#[derive(Debug, Parser)]
#[command(name = "reflectrig", version, about = "Image-based-relighting rig: capture, reconstruct, compress, relight")]
pub struct Cli {
    /// How log lines look: `human` for a terminal, `json` for machines.
    #[arg(long, value_enum, default_value_t = LogFormat::Human, global = true)]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Human,
    Json,
}

/// A progress bar of `len` steps on a terminal's stderr (`{pos}/{len} what, ETA`), hidden
/// elsewhere, for the long processing commands.
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    let bar = indicatif::ProgressBar::new(len);
    if std::io::stderr().is_terminal() {
        bar.set_style(
            indicatif::ProgressStyle::with_template(&format!("{{spinner}} {{msg:12}} [{{bar:30}}] {{pos}}/{{len}} {what}, ETA {{eta}}"))
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the whole chain on the simulated rig and print where the results are.
    Demo {
        /// Where to put the results (default: a fresh folder under the system's temp dir).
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
    /// Reconstruct and compress a dataset into a field file.
    Process(field::ProcessArgs),
    /// Relight a field under new lighting.
    Relight(field::RelightArgs),
    /// Measure reconstruction error (E_avg) per method and pixel class.
    Eval(eval::EvalArgs),
    /// Draw reconstructed reflectance functions of chosen pixels.
    Inspect(eval::InspectArgs),
    /// Export a dataset to .ptm for RTIViewer (.rti and relight's info.json: not yet).
    Export(export::ExportArgs),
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
    Compression(study::CompressionArgs),
}

