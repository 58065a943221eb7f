//! The `reflectrig` binary: parses the command line, hands each subcommand to its job in
//! the library, and prints the job's report. Exit status: 0 done, 1 failed, 2 bad input or
//! a subcommand this build leaves out, 3 a capture stopped but resumable, 4 a capture stopped with
//! a light that may still be on, 5 a complete capture whose `[processing]` hand-off failed or
//! was stopped, 128 + N a batch command ended by signal N (SIGINT, SIGTERM,
//! SIGHUP), its unfinished outputs removed.

mod cli;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use cli::{Bar, Cli, Command};
use reflectrig::jobs;
use reflectrig::rig::RigConfig;

/// `println!` to stdout, which a closed pipe (`reflectrig … | head`) does not panic: the
/// reader has all it wants, and the command goes on to the end of its work. Any other
/// error of stdout (a full disk under `> FILE`) is the command's error.
macro_rules! say {
    () => { to_stdout(format_args!("\n"))? };
    ($($arg:tt)*) => { to_stdout(format_args!("{}\n", format_args!($($arg)*)))? };
}

/// [`say!`] without the line's end.
macro_rules! say_part {
    ($($arg:tt)*) => { to_stdout(format_args!($($arg)*))? };
}

/// `eprintln!` that never panics: where stderr is gone (a closed pipe, a terminal that
/// hung up) the message has nowhere to go, and the command goes on.
macro_rules! esay {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

/// Writes `text` to stdout now; a closed pipe is no error ([`say!`]).
fn to_stdout(text: std::fmt::Arguments) -> std::io::Result<()> {
    match std::io::stdout().write_fmt(text).and_then(|()| std::io::stdout().flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        done => done,
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse_args();
    cli::logging::init(cli.log_format);
    if is_batch(&cli.command) {
        end_at_a_signal();
    }
    let ran = run(cli.command);
    if ENDING.load(std::sync::atomic::Ordering::SeqCst) {
        // The job failed because a signal's watcher is removing what it wrote; the
        // watcher ends the program and says why.
        loop {
            std::thread::park();
        }
    }
    match ran {
        Ok(code) => code,
        Err(e) => {
            // Its status says it failed even where stderr is gone.
            esay!("error: {}", error_chain(e.as_ref()));
            let bad_input = e.chain().any(|cause| cause.downcast_ref::<jobs::JobError>().is_some_and(jobs::JobError::is_bad_input));
            ExitCode::from(if bad_input { 2 } else { 1 })
        }
    }
}

/// An error and its causes, each said once: a cause whose text the error already
/// includes (as `#[error("…: {0}")]` does) is not repeated.
fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        let said = cause.to_string();
        if !text.contains(&said) {
            text = format!("{text}: {said}");
        }
        source = cause.source();
    }
    text
}

/// The commands that read and write files and nothing else. A signal ends them at once
/// ([`end_at_a_signal`]); a capture finishes its exposure and switches the lights off
/// first, and the servers shut down, each by its own handling.
fn is_batch(command: &Command) -> bool {
    matches!(
        command,
        Command::Import { .. }
            | Command::Process(_)
            | Command::Field { .. }
            | Command::Relight(_)
            | Command::Eval(_)
            | Command::Inspect(_)
            | Command::Export(_)
            | Command::Remerge { .. }
            | Command::Calibrate { .. }
            | Command::Study { .. }
    )
}

/// Set once a signal's watcher ends the program ([`end_at_a_signal`]).
static ENDING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// On SIGINT, SIGTERM (what Slurm sends at a time limit) or SIGHUP: removes what the
/// program was writing under a temporary name and ends it, with 128 + the signal's number
/// as its status. Without this, the signal's default action would leave the temporaries
/// (a field's can be as large as the field).
fn end_at_a_signal() {
    let watch = || {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_io().build().ok()?;
        let (name, number) = runtime.block_on(cli::first_signal(true));
        ENDING.store(true, std::sync::atomic::Ordering::SeqCst);
        let removed = reflectrig::dataset::unfinished::remove_all();
        let removed: Vec<String> = removed.iter().map(|p| p.display().to_string()).collect();
        // Not eprintln!, which panics when stderr is gone: that ended this thread, and
        // the program ran on deaf to every signal.
        match removed.as_slice() {
            [] => esay!("{name}: stopped"),
            _ => esay!("{name}: stopped; removed the unfinished {}", removed.join(", ")),
        }
        std::process::exit(128 + number)
    };
    let _ = std::thread::Builder::new().name("signals".into()).spawn(move || {
        let _: Option<()> = watch();
    });
}

/// SIGTERM or SIGINT, logged with what the program does next.
async fn shutdown_signal(next: &'static str) {
    let (name, _) = cli::first_signal(false).await;
    tracing::info!("{name}: {next}");
}

/// One request to the daemon; prints its JSON answer. Exit 0 on 2xx, 1 otherwise.
fn client(socket: Option<PathBuf>, method: &str, uri: &str) -> anyhow::Result<ExitCode> {
    let socket = socket.unwrap_or_else(reflectrig::daemon::default_socket);
    let (status, body) = runtime()?.block_on(reflectrig::daemon::client::request(&socket, method, uri, None))?;
    say!("{}", serde_json::to_string_pretty(&body)?);
    Ok(if (200..300).contains(&status) { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

/// `view`: the pages made first (a field's textures take a while), then served until
/// SIGINT or SIGTERM.
fn view(args: cli::ViewArgs) -> anyhow::Result<ExitCode> {
    use reflectrig::view;
    let socket = args.daemon.as_ref().map(|s| s.clone().unwrap_or_else(reflectrig::daemon::default_socket));
    let (pages, what) = match (&socket, &args.field) {
        (Some(socket), _) => {
            let what = format!("the daemon's capture at {}", socket.display());
            (view::daemon::DaemonPages::new(socket.clone()).router(), what)
        }
        (None, Some(field)) => {
            let pages = view::field::FieldPages::open(field, args.env_maps.as_deref())?;
            (pages.router(), field.display().to_string())
        }
        (None, None) => return Err(jobs::JobError::Invalid("name a field, or --daemon".into()).into()),
    };
    let token = view::random_token().map_err(|e| anyhow::anyhow!("cannot make a token from /dev/urandom: {e}"))?;
    runtime()?.block_on(async {
        let listener =
            tokio::net::TcpListener::bind(("127.0.0.1", args.port)).await.map_err(|e| anyhow::anyhow!("cannot listen on 127.0.0.1:{}: {e}", args.port))?;
        let port = listener.local_addr()?.port();
        // The page waits for a daemon that starts later, but a mistyped socket should not
        // look like a daemon with nothing to say.
        if let Some(socket) = &socket {
            if let Err(e) = reflectrig::daemon::client::request(socket, "GET", "/sessions/current", None).await {
                tracing::warn!("{e} The page shows the capture once it is.");
            }
        }
        say!("{what}: open http://127.0.0.1:{port}/{token}/");
        view::serve(listener, view::site(&token, pages), shutdown_signal("stopping")).await?;
        anyhow::Ok(())
    })?;
    Ok(ExitCode::SUCCESS)
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

/// The whole chain on the small simulated rig, as far as it is built.
#[cfg(feature = "simulated-rig")]
fn demo(out: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    use std::path::Path;

    use reflectrig::dataset::read::Captured;
    use reflectrig::jobs::capture::CaptureSpec;
    use reflectrig::jobs::eval::{EvalSpec, InspectSpec, Methods, Subset};
    use reflectrig::jobs::export::{ExportSpec, Format};
    use reflectrig::jobs::relight::RelightSpec;
    use reflectrig::relight::LightSpec;

    /// The small simulated rig, built in so that `demo` runs from any directory.
    const SIM_SMALL: &str = include_str!("../rig-configs/sim-small.toml");

    let out = match out {
        Some(d) => d,
        None => {
            let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
            PathBuf::from("reflectrig-demo").join(format!("run-{secs}"))
        }
    };
    let dir = tempfile::tempdir()?;
    let config_path = dir.path().join("sim-small.toml");
    std::fs::write(&config_path, SIM_SMALL)?;
    let config = RigConfig::parse(Path::new("rig-configs/sim-small.toml"), SIM_SMALL)?;
    say!("reflectrig demo: a dry-run capture on the simulated rig\n");
    say_part!("{}", cli::check_config::summary(&config));
    say!();
    let spec = CaptureSpec::from_options(Some(config_path), Some(out.join("dataset")), None, true, false)?;
    let started = std::time::Instant::now();
    let ended = runtime()?.block_on(cli::capture::run(&spec))?;
    let (message, code) = cli::capture::report(&ended, true);
    say!("{message} ({:.1} s)", started.elapsed().as_secs_f64());
    let dataset = ended.dir;
    if code != 0 {
        return Ok(ExitCode::from(code));
    }
    // The capture's own handling of SIGINT and SIGTERM is over (and took their default
    // action away); the rest of the demo is batch work.
    end_at_a_signal();
    say!("\nthe dataset: {}", dataset.display());
    say!("  manifest.toml, journal.jsonl, samples/NNNN.exr (f32 RGB, radiance per unit irradiance), classes.png");

    say!("\nreflectrig eval: E_avg of every method, reconstructed from the 320 regular samples, against all 1280\n");
    let eval = EvalSpec { dataset: dataset.clone(), methods: Methods::All, subset: Subset::Regular(320), chart: Some(out.join("e_avg.png")), lobes: false };
    let report = jobs::eval::eval(&eval, &Bar::new())?;
    say_part!("{}", cli::report::eval(&report, cli::Format::Table)?);
    say!("the chart: {}", report.chart.display());

    // A glossy pixel (the highlight's lobe) and a shadowed one, for the pictures.
    let captured = Captured::open(&dataset)?;
    let pixels = demo_pixels(&captured);
    let inspect = InspectSpec {
        dataset: dataset.clone(),
        pixels: pixels.clone(),
        methods: "zoh,linear,ptm,sh5,sh15,wavelet97,mba".parse::<Methods>()?,
        subset: Subset::All,
        false_colour: false,
        lobes: None,
        out: out.join("inspect"),
    };
    let sheet = jobs::eval::inspect(&inspect)?.sheet;
    let listed: Vec<String> = pixels.iter().map(|(x, y)| format!("{x},{y}")).collect();
    say!("\nreflectrig inspect: reconstructed functions of pixels {} on the paraboloid disk", listed.join(" and "));
    say!("the contact sheet: {}", sheet.display());

    let field = jobs::process::processed_field(&dataset);
    if let Some(p) = &config.processing {
        say!("\nthe capture's [processing] hand-off: {} reconstruction, {} coefficients, {}", p.method, p.basis, p.selection);
    }
    say!("the field: {}", field.display());
    let relight = RelightSpec {
        field,
        light: LightSpec::SliverAnimation { frames: 32, width_deg: 11.25 },
        out: out.join("relit"),
        relighting: reflectrig::jobs::relight::Relighting::Cut(reflectrig::jobs::relight::DEFAULT_CUT),
        force: false,
    };
    let relit = jobs::relight::relight_frames(&relight, &Bar::new())?;
    say!("\nreflectrig relight: a light sliver 11.25° wide turning around the object, {} frames, {:.2} ms each", relit.frames, relit.seconds_per_frame * 1e3);
    say!("the frames: {} (frame_NNNN.exr linear, frame_NNNN.png tone-mapped)", relight.out.display());
    say!("\nreflectrig export: the object for the RTI viewers, fitted in the camera's frame on display values");
    for (format, name) in [(Format::Ptm, "object.ptm"), (Format::Rti, "object.rti"), (Format::Web, "web")] {
        let spec = ExportSpec::new(&dataset, format, &out.join(name));
        let done = jobs::export::export(&spec, &jobs::Silent)?;
        say_part!("{}", cli::report::export(&spec, &done));
    }
    say!("(RTIViewer opens object.ptm and object.rti; OpenLIME and relight's viewer open web/info.json)");
    Ok(ExitCode::SUCCESS)
}

#[cfg(not(feature = "simulated-rig"))]
fn demo(_: Option<PathBuf>) -> anyhow::Result<ExitCode> {
    esay!("reflectrig demo runs on the simulated rig, which this build leaves out (the `simulated-rig` feature). Nothing was done.");
    Ok(ExitCode::from(2))
}

/// The first specular and the first shadowed pixel of the class mask (or the centre).
#[cfg(feature = "simulated-rig")]
fn demo_pixels(captured: &reflectrig::dataset::read::Captured) -> Vec<(usize, usize)> {
    let w = captured.width;
    let mut out = Vec::new();
    if let Some(classes) = &captured.classes {
        for grey in [255u8, 170] {
            // The middle one of the class, away from its edges.
            let of: Vec<usize> = (0..classes.len()).filter(|&p| classes[p] == grey).collect();
            if let Some(&p) = of.get(of.len() / 2) {
                out.push((p % w, p / w));
            }
        }
    }
    if out.is_empty() {
        out.push((w / 2, captured.height / 2));
    }
    out
}

#[cfg(feature = "simulated-rig")]
fn bracketing(config: PathBuf, every: usize) -> anyhow::Result<ExitCode> {
    let spec = jobs::study::bracketing::BracketingSpec { config, every };
    let report = runtime()?.block_on(jobs::study::bracketing::bracketing(&spec))?;
    say_part!("{}", cli::report::bracketing(&report));
    Ok(ExitCode::SUCCESS)
}

#[cfg(not(feature = "simulated-rig"))]
fn bracketing(_: PathBuf, _: usize) -> anyhow::Result<ExitCode> {
    esay!("reflectrig study bracketing runs on the simulated rig, which this build leaves out (the `simulated-rig` feature). Nothing was done.");
    Ok(ExitCode::from(2))
}

fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::CheckConfig { file } => Ok(match RigConfig::load(&file) {
            Ok(config) => {
                say_part!("{}", cli::check_config::summary(&config));
                ExitCode::SUCCESS
            }
            Err(e) => {
                esay!("error: {e}");
                ExitCode::from(2)
            }
        }),
        Command::Capture { config, out, resume, dry_run, verify } => {
            let spec = match jobs::capture::CaptureSpec::from_options(config, out, resume, dry_run, verify) {
                Ok(spec) => spec,
                Err(e) => {
                    esay!("error: {e}");
                    return Ok(ExitCode::from(2));
                }
            };
            let ended = runtime()?.block_on(cli::capture::run(&spec))?;
            let (message, code) = cli::capture::report(&ended, dry_run);
            say!("{message}");
            Ok(ExitCode::from(code))
        }
        Command::Demo { out } => demo(out),
        Command::Daemon { socket } => {
            let socket = socket.unwrap_or_else(reflectrig::daemon::default_socket);
            runtime()?.block_on(async {
                let listener = reflectrig::daemon::bind(&socket).map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", socket.display()))?;
                tracing::info!("listening on {}", socket.display());
                reflectrig::daemon::serve(listener, shutdown_signal("finishing the exposure in flight")).await?;
                let _ = std::fs::remove_file(&socket);
                tracing::info!("stopped; lights off");
                anyhow::Ok(())
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Bracketing { config, every } } => bracketing(config, every),
        Command::LightsOff { rig } => {
            let port = runtime()?.block_on(jobs::capture::lights_off(&rig))?;
            say!("every light of the brace on {port} is off");
            Ok(ExitCode::SUCCESS)
        }
        Command::Import { lp, out } => {
            let n = reflectrig::dataset::import::import(&lp, &out).map_err(jobs::JobError::from)?;
            say!("imported {n} samples into {}; next: reflectrig eval {} --subset {}", out.display(), out.display(), jobs::eval::suggested_subset(n));
            Ok(ExitCode::SUCCESS)
        }
        Command::Process(args) if args.slurm.is_some() => {
            let spec = jobs::slurm::SlurmSpec {
                process: args.spec()?,
                shards: args.slurm.unwrap_or(1),
                partition: args.partition.clone(),
                time: args.time.clone(),
                program: std::env::current_exe()?,
            };
            let submitted = jobs::slurm::submit(&spec)?;
            say!(
                "submitted {} shard(s) as Slurm job array {} and the merge into {} as job {} (parts and logs in {})",
                spec.shards,
                submitted.array_job,
                submitted.out.display(),
                submitted.merge_job,
                submitted.parts.display()
            );
            if args.wait {
                say!("waiting for them; a signal ends the waiting, not the jobs (`scancel {} {}` ends those)", submitted.array_job, submitted.merge_job);
                jobs::slurm::wait(&submitted, std::time::Duration::from_secs(1))?;
                say!("{}: merged from {} shard(s)", submitted.out.display(), spec.shards);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Field { command: cli::FieldCommand::Merge { parts, out } } => {
            jobs::output_file("--out", &out)?;
            jobs::refuse_output_in_dataset("--out", &out)?;
            let merged = reflectrig::field::merge::merge(&parts, &out)?;
            say!("{}: {} parts, {} tiles, {} bytes", out.display(), merged.parts, merged.tiles, merged.bytes);
            Ok(ExitCode::SUCCESS)
        }
        Command::Process(args) => {
            let spec = args.spec()?;
            let p = jobs::process::process(&spec, &Bar::new())?;
            // A shard may hold no pixel; it has no per-pixel figures.
            let per_pixel = match p.pixels {
                0 => String::new(),
                n => format!(" ({:.1} per pixel)", p.bytes as f64 / n as f64),
            };
            say!(
                "{}: {} pixels, {:.1} coefficients per pixel on average, {} bytes{per_pixel}, {:.1} s",
                spec.out.display(),
                p.pixels,
                p.average_coefficients,
                p.bytes,
                p.seconds
            );
            let busy: f64 = p.stage_seconds.iter().sum::<f64>().max(1e-9);
            let shares: Vec<String> = jobs::process::STAGES
                .iter()
                .zip(p.stage_seconds)
                .filter(|&(s, t)| *s != "lobes" || t > 0.0)
                .map(|(s, t)| format!("{s} {:.0} %", 100.0 * t / busy))
                .collect();
            say!("{:.0} object pixels per second; time by stage: {}; peak memory {:.0} MB", p.pixels_per_second(), shares.join(", "), p.peak_memory_mb);
            if p.models.len() > 1 || matches!(spec.method, reflectrig::recon::Method::Auto { .. }) {
                let models: Vec<String> = p.models.iter().map(|(m, n)| format!("{m} {:.1} %", 100.0 * *n as f64 / p.pixels.max(1) as f64)).collect();
                say!("pixels per model (mbaL: MBA stopped after L levels, kept as its lattice): {}", models.join(", "));
            }
            if let Some((pixels, mean)) = p.loosened {
                say!(
                    "{pixels} full-depth pixels ({:.1} % of all) took a threshold looser than the rule's, {:.2} % on average, by their held-out error (at most {} %)",
                    100.0 * pixels as f64 / p.pixels.max(1) as f64,
                    100.0 * mean,
                    100.0 * reflectrig::recon::auto::CEILING
                );
            }
            if let Some((outcomes, lobes)) = &p.lobes {
                let shares: Vec<String> = outcomes.iter().map(|(m, n)| format!("{m} {:.1} %", 100.0 * *n as f64 / p.pixels.max(1) as f64)).collect();
                say!("specular lobes: {lobes} kept; pixels by the fit's outcome: {}", shares.join(", "));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::View(args) => view(args),
        Command::Relight(args) => {
            let spec = args.spec();
            let relit = jobs::relight::relight_frames(&spec, &Bar::new())?;
            say!("{} frames in {} (frame_NNNN.exr, frame_NNNN.png), {:.4} s per frame to relight", relit.frames, spec.out.display(), relit.seconds_per_frame);
            match relit.kept {
                Some((kept, shared)) => say!(
                    "lighting cut: {kept:.0} of the {shared:.0} coefficients the lighting and the field share kept per frame, estimated error at most {:.3} %{}",
                    100.0 * relit.estimate,
                    if relit.mapped { "" } else { " (an older field, laid out in memory: `reflectrig process` it again to map it)" }
                ),
                None => say!("exact: every kept coefficient of every pixel"),
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval(args) => {
            let report = jobs::eval::eval(&args.spec(), &Bar::new())?;
            say_part!("{}", cli::report::eval(&report, args.format)?);
            esay!("chart: {}", report.chart.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Inspect(args) if args.model_map.is_some() => {
            let field = args.model_map.clone().unwrap_or_default();
            let method = reflectrig::field::file::Reader::open(&field)?.header.method;
            jobs::output_file("--out", &args.out)?;
            jobs::refuse_output_inside("--out", &field, &args.out)?;
            let counts = reflectrig::eval::model_map::model_map(&field, &args.out)?;
            let object: usize = counts.iter().filter(|(m, _)| m.is_some()).map(|(_, n)| n).sum();
            let shares: Vec<String> =
                counts.iter().filter_map(|(m, n)| m.map(|m| format!("{} {:.1} %", m.name_in(&method), 100.0 * *n as f64 / object.max(1) as f64))).collect();
            say!("model map: {} ({} pixels kept: {})", args.out.display(), object, shares.join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Command::Inspect(args) => {
            let inspected = jobs::eval::inspect(&args.spec())?;
            for ((x, y), fit) in args.pixels.iter().zip(&inspected.fits) {
                let lobes: Vec<String> = fit
                    .lobes
                    .iter()
                    .map(|l| {
                        let (theta, phi) = l.centre_deg();
                        format!("a lobe at θ {theta:.2}° φ {phi:.2}°, α {:.4}", l.alpha)
                    })
                    .collect();
                let lobes = if lobes.is_empty() { String::new() } else { format!(": {}", lobes.join("; ")) };
                say!("pixel {x},{y}: {}{lobes}", fit.outcome.name());
            }
            say!("contact sheet: {}", inspected.sheet.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Compression(args) } => {
            let spec = args.spec();
            let report = jobs::study::compression::compression(&spec, &Bar::new())?;
            say_part!("{}", cli::report::compression(&report));
            say!("written to {}: {}", spec.out.display(), report.files.join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Lobes(args) } => {
            let spec = args.spec();
            let report = jobs::study::lobes::lobes(&spec)?;
            say_part!("{}", cli::report::lobes(&report));
            say!("written to {}: {}", spec.out.display(), report.files.join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Auto(args) } => {
            let spec = args.spec()?;
            let report = jobs::study::auto::auto(&spec, &Bar::new())?;
            say_part!("{}", cli::report::auto(&report));
            say!("written to {}: {}", spec.out.display(), report.files.join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Tradeoff(args) } => {
            let spec = match args.spec() {
                Ok(spec) => spec,
                Err(e) => {
                    esay!("error: {e}");
                    return Ok(ExitCode::from(2));
                }
            };
            let report = jobs::study::tradeoff::tradeoff(&spec, &Bar::new())?;
            say_part!("{}", cli::report::tradeoff(&report));
            say!("written to {}: {}", spec.out.display(), report.files.join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Command::Status { socket } => client(socket, "GET", "/sessions/current"),
        Command::Pause { socket } => client(socket, "POST", "/sessions/current/pause"),
        Command::Resume { socket } => client(socket, "POST", "/sessions/current/resume"),
        Command::Abort { socket } => client(socket, "POST", "/sessions/current/abort"),
        Command::Remerge { dataset } => {
            let report = jobs::remerge::remerge(&jobs::remerge::RemergeSpec { dataset: dataset.clone() }, &Bar::new())?;
            say!("{}: {} samples rebuilt from their RAW files byte for byte", dataset.display(), report.identical + report.restored.len());
            if !report.restored.is_empty() {
                say!("  written again (missing or damaged on disk): {:?}", report.restored);
            }
            for (index, why) in &report.differing {
                esay!("  sample {index}: {why}; left as it was");
            }
            if report.differing.is_empty() {
                Ok(ExitCode::SUCCESS)
            } else {
                esay!("{} samples could not be rebuilt as the capture wrote them", report.differing.len());
                Ok(ExitCode::FAILURE)
            }
        }
        Command::Calibrate { dataset, mirror_sphere, grey_target, out } => {
            let spec = jobs::calibrate::CalibrateSpec { dataset, mirror_sphere, grey_target, out };
            let report = jobs::calibrate::calibrate(&spec, &Bar::new())?;
            say_part!("{}", cli::report::calibration(&report));
            say!("written: {} (name it in a rig config as [rig] calibration = \"…\")", spec.out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Export(args) => {
            let spec = args.spec();
            if let Err(e) = spec.check() {
                esay!("error: {e}");
                return Ok(ExitCode::from(2));
            }
            let done = jobs::export::export(&spec, &Bar::new())?;
            say_part!("{}", cli::report::export(&spec, &done));
            Ok(ExitCode::SUCCESS)
        }
    }
}
