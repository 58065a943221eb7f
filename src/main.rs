//! The `reflectrig` binary: parses the command line and hands each subcommand to the
//! library. Exit status: 0 done, 1 failed, 2 bad input or a subcommand not built yet.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use reflectrig::cli::capture::CaptureArgs;
use reflectrig::cli::{self, Cli, Command};
use reflectrig::rig::RigConfig;

/// The small simulated rig, built in so that `demo` runs from any directory.
const SIM_SMALL: &str = include_str!("../rig-configs/sim-small.toml");

fn main() -> ExitCode {
    let cli = Cli::parse();
    cli::logging::init(cli.log_format);
    match run(cli.command) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    match (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) {
        (Ok(mut term), Ok(mut int)) => {
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM: finishing the exposure in flight"),
                _ = int.recv() => tracing::info!("SIGINT: finishing the exposure in flight"),
            }
        }
        _ => std::future::pending().await,
    }
}

/// One request to the daemon; prints its JSON answer. Exit 0 on 2xx, 1 otherwise.
fn client(socket: Option<PathBuf>, method: &str, uri: &str) -> anyhow::Result<ExitCode> {
    let socket = socket.unwrap_or_else(reflectrig::daemon::default_socket);
    let (status, body) = runtime()?.block_on(reflectrig::daemon::client::request(&socket, method, uri, None))?;
    println!("{}", serde_json::to_string_pretty(&body)?);
    Ok(if (200..300).contains(&status) { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

/// The whole chain on the small simulated rig, as far as it is built.
fn demo(out: Option<PathBuf>) -> anyhow::Result<ExitCode> {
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
    println!("reflectrig demo: a dry-run capture on the simulated rig\n");
    print!("{}", cli::check_config::summary(&config));
    println!();
    let args = CaptureArgs { config: Some(config_path), out: Some(out.join("dataset")), resume: None, dry_run: true, verify: false };
    let started = std::time::Instant::now();
    let (dataset, outcome) = runtime()?.block_on(cli::capture::run(args))?;
    let (message, code) = cli::capture::report(&dataset, &outcome, true);
    println!("{message} ({:.1} s)", started.elapsed().as_secs_f64());
    if code != 0 {
        return Ok(ExitCode::from(code));
    }
    println!("\nthe dataset: {}", dataset.display());
    println!("  manifest.toml, journal.jsonl, samples/NNNN.exr (f32 RGB, radiance per unit irradiance), classes.png");

    println!("\nreflectrig eval: E_avg of every method, reconstructed from the 320 regular samples, against all 1280\n");
    let chart = out.join("e_avg.png");
    let eval = cli::eval::EvalArgs {
        dataset: dataset.clone(),
        methods: "all".into(),
        subset: "320".into(),
        format: cli::eval::Format::Table,
        chart: Some(chart.clone()),
    };
    let (report, chart) = cli::eval::eval(&eval)?;
    print!("{report}");
    println!("the chart: {}", chart.display());

    // A glossy pixel (the highlight's lobe) and a shadowed one, for the pictures.
    let captured = reflectrig::capture::read::Captured::open(&dataset)?;
    let pixels = demo_pixels(&captured);
    let inspect = cli::eval::InspectArgs {
        dataset: dataset.clone(),
        pixels: pixels.clone(),
        methods: "zoh,linear,ptm,sh5,sh15,wavelet97,mba".into(),
        subset: "all".into(),
        false_colour: false,
        out: out.join("inspect"),
    };
    let sheet = cli::eval::inspect(&inspect)?;
    let listed: Vec<String> = pixels.iter().map(|(x, y)| format!("{x},{y}")).collect();
    println!("\nreflectrig inspect: reconstructed functions of pixels {} on the paraboloid disk", listed.join(" and "));
    println!("the contact sheet: {}", sheet.display());

    let field = cli::field::processed_field(&dataset);
    if let Some(p) = &config.processing {
        println!("\nthe capture's [processing] hand-off: {} reconstruction, {} coefficients, {}", p.method, p.basis, p.selection);
    }
    println!("the field: {}", field.display());
    let relight = cli::field::RelightArgs { field, light: "sliver-anim:32:11.25".into(), out: out.join("relit") };
    let (frames, seconds) = cli::field::relight_frames(&relight)?;
    println!("\nreflectrig relight: a light sliver 11.25° wide turning around the object, {frames} frames, {:.2} ms each", seconds * 1e3);
    println!("the frames: {} (frame_NNNN.exr linear, frame_NNNN.png tone-mapped)", relight.out.display());
    let ptm = cli::export::ExportArgs { dataset: dataset.clone(), format: "ptm".into(), exposure: None, out: out.join("object.ptm") };
    if let Some(done) = cli::export::export(&ptm)? {
        println!("\nreflectrig export: the biquadratic PTM of every pixel for RTIViewer, white at {:.4}", done.exposure);
        println!("the PTM: {}", ptm.out.display());
    }
    println!("\nNot built yet: export to .rti (HSH) and relight's info.json.");
    Ok(ExitCode::SUCCESS)
}

/// The first specular and the first shadowed pixel of the class mask (or the centre).
fn demo_pixels(captured: &reflectrig::capture::read::Captured) -> Vec<(usize, usize)> {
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

fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::CheckConfig { file } => Ok(match RigConfig::load(&file) {
            Ok(config) => {
                print!("{}", cli::check_config::summary(&config));
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(2)
            }
        }),
        Command::Capture { config, out, resume, dry_run, verify } => {
            let args = CaptureArgs { config, out, resume, dry_run, verify };
            let (dir, outcome) = runtime()?.block_on(cli::capture::run(args))?;
            let (message, code) = cli::capture::report(&dir, &outcome, dry_run);
            println!("{message}");
            Ok(ExitCode::from(code))
        }
        Command::Demo { out } => demo(out),
        Command::Daemon { socket } => {
            let socket = socket.unwrap_or_else(reflectrig::daemon::default_socket);
            runtime()?.block_on(async {
                let listener = reflectrig::daemon::bind(&socket).map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", socket.display()))?;
                tracing::info!("listening on {}", socket.display());
                reflectrig::daemon::serve(listener, shutdown_signal()).await?;
                let _ = std::fs::remove_file(&socket);
                tracing::info!("stopped; lights off");
                anyhow::Ok(())
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Bracketing { config, every } } => {
            print!("{}", cli::study::bracketing(&config, every)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::LightsOff { rig } => {
            println!("{}", runtime()?.block_on(cli::capture::lights_off(&rig))?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Import { lp, out } => {
            let n = reflectrig::capture::import::import(&lp, &out)?;
            println!("imported {n} samples into {}; next: reflectrig eval {} --subset every:4", out.display(), out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Process(args) => {
            let p = cli::field::process(&args)?;
            println!(
                "{}: {} pixels, {:.1} coefficients per pixel on average, {} bytes ({:.1} per pixel), {:.1} s",
                args.out.display(),
                p.pixels,
                p.average_coefficients,
                p.bytes,
                p.bytes as f64 / p.pixels.max(1) as f64,
                p.seconds
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Relight(args) => {
            let (frames, seconds) = cli::field::relight_frames(&args)?;
            println!("{frames} frames in {} (frame_NNNN.exr, frame_NNNN.png), {:.4} s per frame to relight", args.out.display(), seconds);
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval(args) => {
            let (report, chart) = cli::eval::eval(&args)?;
            print!("{report}");
            eprintln!("chart: {}", chart.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Inspect(args) => {
            let sheet = cli::eval::inspect(&args)?;
            println!("contact sheet: {}", sheet.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Study { study: cli::Study::Compression(args) } => {
            let (table, files) = cli::study::compression(&args)?;
            print!("{table}");
            println!("written to {}: {}", args.out.display(), files.join(", "));
            Ok(ExitCode::SUCCESS)
        }
        Command::Status { socket } => client(socket, "GET", "/sessions/current"),
        Command::Pause { socket } => client(socket, "POST", "/sessions/current/pause"),
        Command::Resume { socket } => client(socket, "POST", "/sessions/current/resume"),
        Command::Abort { socket } => client(socket, "POST", "/sessions/current/abort"),
        Command::Export(args) => match cli::export::export(&args)? {
            Some(done) => {
                println!(
                    "{}: PTM_FORMAT_RGB, {} × {} pixels, white at {:.4} radiance per unit irradiance, {} bytes",
                    args.out.display(),
                    done.width,
                    done.height,
                    done.exposure,
                    done.bytes
                );
                Ok(ExitCode::SUCCESS)
            }
            None => {
                eprintln!("reflectrig export --format {}: not built yet (only ptm is). Nothing was done.", args.format);
                Ok(ExitCode::from(2))
            }
        },
    }
}
