//! The `reflectrig-sim` binary: serves the simulated world, renders its ground truth, and
//! stands in for `gphoto2` in front of a served world's camera.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use reflectrig_core::image_io::{write_exr, write_preview};
use reflectrig_core::lighting::{EnvMap, Lighting};
use reflectrig_sim::camera_socket::CameraClient;
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::optics::Optics;
use reflectrig_sim::output::write_classes;
use reflectrig_sim::serve::Served;
use reflectrig_sim::truth::render;

#[derive(Debug, Parser)]
#[command(name = "reflectrig-sim", version, about = "The simulated reflectrig: world, firmware, ground truth")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Start the world: firmware on pseudo-terminals and the camera on a Unix socket.
    Serve {
        #[arg(long)]
        config: PathBuf,
        /// Where the stable port links and the camera socket go (default: a temp folder).
        #[arg(long)]
        dir: Option<PathBuf>,
    },
    /// Render ground truth (no noise) under a lighting, as EXRs, plus classes.png.
    Render {
        #[arg(long)]
        config: PathBuf,
        /// `sliver`, `dir:THETA:PHI` (degrees, object frame) or `env:FILE.exr`.
        #[arg(long)]
        light: String,
        /// For a sliver: this many frames, frame i at azimuth i · 360° / N.
        #[arg(long, default_value_t = 1)]
        azimuths: u32,
        /// For a single sliver frame: its azimuth in degrees.
        #[arg(long, default_value_t = 0.0)]
        azimuth: f64,
        /// For a sliver: its width in degrees.
        #[arg(long, default_value_t = 11.25)]
        width: f64,
        #[arg(long)]
        out: PathBuf,
        /// Also write a tone-mapped PNG of each frame under `preview/`.
        #[arg(long)]
        preview: bool,
    },
    /// The subset of the gphoto2 command line the controller's gphoto2 backend uses,
    /// served by a running `reflectrig-sim serve` (`--socket` or REFLECTRIG_SIM_CAMERA).
    #[command(disable_help_flag = true)]
    Gphoto2 {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Time the world's rendering of every direction of a config, against one thread.
    Bench {
        #[arg(long)]
        config: PathBuf,
    },
}

fn load(path: &Path) -> Result<SimConfig> {
    // A rig config is a few kB: the controller's own limit.
    let text = reflectrig_core::text::read_bounded(path, 1 << 20).with_context(|| format!("cannot read {}", path.display()))?;
    match SimConfig::parse(&text) {
        Ok(Some(c)) => Ok(c),
        Ok(None) => bail!("{}: no [simulator] section: this rig has no simulated world", path.display()),
        Err(e) => bail!("{}: {e}", path.display()),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve { config, dir } => serve(&config, dir),
        Command::Render { config, light, azimuths, azimuth, width, out, preview } => render_cmd(&config, &light, azimuths, azimuth, width, &out, preview),
        Command::Gphoto2 { args } => return gphoto2(&args),
        Command::Bench { config } => bench(&config),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reflectrig-sim: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn serve(config: &Path, dir: Option<PathBuf>) -> Result<()> {
    use nix::sys::signal::{SigSet, Signal};
    let config = load(config)?;
    // Block the signals before any thread starts, so that only this one takes them.
    let mut signals = SigSet::empty();
    signals.add(Signal::SIGTERM);
    signals.add(Signal::SIGINT);
    signals.thread_block().context("cannot block SIGTERM and SIGINT")?;
    let dir = dir.unwrap_or_else(|| std::env::temp_dir().join(format!("reflectrig-sim-{}", std::process::id())));
    let mut served = Served::start(config, &dir).with_context(|| format!("cannot start the world in {}", dir.display()))?;
    use std::io::Write;
    let mut stdout = std::io::stdout();
    write!(stdout, "{}", served.announcement())?;
    stdout.flush()?;
    eprintln!("reflectrig-sim: serving; stable links in {}; SIGTERM or SIGINT to stop", dir.display());
    let signal = signals.wait().context("waiting for a signal")?;
    eprintln!("reflectrig-sim: {signal:?}: stopping");
    served.shutdown();
    Ok(())
}

fn parse_light(spec: &str, azimuth: f64, width: f64, azimuths: u32) -> Result<Vec<Lighting>> {
    if spec == "sliver" {
        if !(reflectrig_core::lighting::NARROWEST_SLIVER_DEG..=360.0).contains(&width) {
            bail!("--width {width}: a sliver is from 1e-20 to 360 degrees wide");
        }
        if azimuths == 0 {
            bail!("--azimuths 0: at least one frame");
        }
        return Ok(if azimuths == 1 {
            vec![Lighting::Sliver { azimuth_deg: azimuth, width_deg: width }]
        } else {
            (0..azimuths).map(|i| Lighting::Sliver { azimuth_deg: f64::from(i) * 360.0 / f64::from(azimuths), width_deg: width }).collect()
        });
    }
    if let Some(rest) = spec.strip_prefix("dir:") {
        let parts: Vec<&str> = rest.split(':').collect();
        let [t, p] = parts.as_slice() else { bail!("--light {spec}: expected dir:THETA:PHI in degrees") };
        let (theta, phi): (f64, f64) = (t.trim().parse()?, p.trim().parse()?);
        if !(0.0..=90.0).contains(&theta) || !phi.is_finite() {
            bail!("--light {spec}: THETA is a zenith angle from 0 to 90 degrees");
        }
        return Ok(vec![Lighting::Directional { theta_deg: theta, phi_deg: phi }]);
    }
    if let Some(file) = spec.strip_prefix("env:") {
        return Ok(vec![Lighting::Env { map: std::sync::Arc::new(EnvMap::read(Path::new(file))?), rotation_deg: 0.0 }]);
    }
    bail!("--light {spec}: expected sliver, dir:THETA:PHI or env:FILE.exr")
}

fn render_cmd(config: &Path, light: &str, azimuths: u32, azimuth: f64, width: f64, out: &Path, preview: bool) -> Result<()> {
    let config = load(config)?;
    let lightings = parse_light(light, azimuth, width, azimuths)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let optics = Optics::new(&config);
    let (w, h) = (optics.view.width, optics.view.height);
    write_classes(&out.join("classes.png"), &optics)?;
    for (i, lighting) in lightings.iter().enumerate() {
        let image = render(&optics, lighting);
        let path = out.join(format!("frame_{i:04}.exr"));
        write_exr(&path, w, h, &image)?;
        if preview {
            std::fs::create_dir_all(out.join("preview"))?;
            write_preview(&out.join(format!("preview/frame_{i:04}.png")), w, h, &image)?;
        }
        eprintln!("reflectrig-sim: {}/{} {}", i + 1, lightings.len(), path.display());
    }
    println!("{}", out.display());
    Ok(())
}

/// gphoto2's way of writing a shutter speed.
fn shutter_text(seconds: f64) -> String {
    let inverse = 1.0 / seconds;
    if seconds < 1.0 && (inverse - inverse.round()).abs() < 1e-6 * inverse {
        format!("1/{}", inverse.round())
    } else {
        format!("{seconds}")
    }
}

fn parse_shutter(text: &str) -> Option<f64> {
    let text = text.trim().trim_end_matches('s');
    match text.split_once('/') {
        Some((a, b)) => Some(a.parse::<f64>().ok()? / b.parse::<f64>().ok()?),
        None => text.parse().ok(),
    }
}

/// gphoto2's exit status for a failed action.
fn gphoto2_error(message: &str) -> ExitCode {
    eprintln!("*** Error ({message}) ***");
    ExitCode::from(1)
}

/// One gphoto2 action on the camera, printing what gphoto2 prints; `Err` is the text of
/// gphoto2's `*** Error (…) ***`.
fn gphoto2_action(camera: &mut CameraClient, action: &str, arg: &str, filename: Option<&str>) -> Result<(), String> {
    match action {
        "set" => {
            let Some(("shutterspeed", v)) = arg.split_once('=').or_else(|| arg.split_once(' ')) else {
                return Err(format!("-2: 'Bad parameters': only shutterspeed=VALUE is supported, got {arg}"));
            };
            let seconds = parse_shutter(v).ok_or_else(|| format!("-2: 'Bad parameters': shutterspeed {v}"))?;
            camera.request(&format!("SET shutterspeed {seconds}")).map_err(|e| format!("-1: '{e}'"))?;
        }
        "get" => {
            if arg != "shutterspeed" {
                return Err(format!("-2: 'Bad parameters': {arg} not found in configuration tree"));
            }
            let seconds = camera.request("GET shutterspeed").map_err(|e| format!("-1: '{e}'"))?;
            let seconds: f64 = seconds.parse().map_err(|e| format!("-1: '{e}'"))?;
            println!("Label: Shutter Speed\nReadonly: 0\nType: RADIO\nCurrent: {}\nEND", shutter_text(seconds));
        }
        _ => {
            // `%C` is gphoto2's placeholder for the camera's own file suffix: this
            // camera's RAW files are DNG.
            let name = filename.unwrap_or("capt0000.png").replace("%C", "dng");
            let format = if name.ends_with(".tif") || name.ends_with(".tiff") {
                "tiff"
            } else if name.ends_with(".dng") {
                "dng"
            } else {
                "png"
            };
            let path = std::path::absolute(&name).unwrap_or_else(|_| PathBuf::from(&name));
            match camera.request(&format!("CAPTURE {format} {}", path.display())) {
                Ok(_) => {
                    println!("New file is in location /capt0000.cr2 on the camera");
                    println!("Saving file as {name}");
                    println!("Deleting file /capt0000.cr2 on the camera");
                }
                Err(e) if e.contains("busy") => return Err("-110: 'I/O in progress'".into()),
                Err(e) => return Err(format!("-1: '{e}'")),
            }
        }
    }
    Ok(())
}

/// `gphoto2 --shell` with input that is not a terminal: a prompt, the command echoed,
/// its output, errors on standard output, until `exit` or the end of the input.
fn gphoto2_shell(camera: &mut CameraClient, filename: Option<&str>) -> ExitCode {
    use std::io::{BufRead, Write};
    let cwd = std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_else(|_| "./".into());
    let mut lines = std::io::stdin().lock().lines();
    loop {
        print!("gphoto2: {{{cwd}}} /> ");
        let _ = std::io::stdout().flush();
        let Some(Ok(line)) = lines.next() else {
            println!();
            return ExitCode::SUCCESS;
        };
        println!("{line}");
        let line = line.trim();
        let (command, arg) = line.split_once(' ').map_or((line, ""), |(c, a)| (c, a.trim()));
        let action = match command {
            "" => continue,
            "exit" | "quit" | "q" => return ExitCode::SUCCESS,
            "set-config" | "set-config-value" => "set",
            "get-config" => "get",
            "capture-image-and-download" => "capture",
            _ => {
                eprintln!("*** Error: Invalid command. ***");
                continue;
            }
        };
        if let Err(e) = gphoto2_action(camera, action, arg, filename) {
            println!("*** Error ({e}) ***");
        }
    }
}

fn gphoto2(args: &[String]) -> ExitCode {
    let mut socket = std::env::var_os("REFLECTRIG_SIM_CAMERA").map(PathBuf::from);
    let mut filename: Option<String> = None;
    let mut actions = Vec::new();
    let mut shell = false;
    // Stands in for a gphoto2 built without its shell.
    let refuse_shell = std::env::var_os("REFLECTRIG_SIM_GPHOTO2_NO_SHELL").is_some();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let (flag, inline) = match a.split_once('=') {
            Some((f, v)) if f.starts_with("--") => (f.to_string(), Some(v.to_string())),
            _ => (a.clone(), None),
        };
        let mut value = || inline.clone().or_else(|| it.next().cloned());
        match flag.as_str() {
            "--socket" => socket = value().map(PathBuf::from),
            "--filename" => filename = value(),
            "--set-config-value" | "--set-config" => actions.push(("set", value().unwrap_or_default())),
            "--get-config" => actions.push(("get", value().unwrap_or_default())),
            "--capture-image-and-download" => actions.push(("capture", String::new())),
            "--shell" if !refuse_shell => shell = true,
            "--force-overwrite" | "--quiet" | "--keep" => {}
            "--port" | "--camera" => {
                value();
            }
            other => return gphoto2_error(&format!("-1: 'Unknown option {other}'")),
        }
    }
    let Some(socket) = socket else {
        return gphoto2_error("-105: 'Unknown model': no camera socket; pass --socket or set REFLECTRIG_SIM_CAMERA");
    };
    let mut camera = match CameraClient::connect(&socket) {
        Ok(c) => c,
        Err(e) => return gphoto2_error(&format!("-105: 'Unknown model': {}: {e}", socket.display())),
    };
    for (action, arg) in actions {
        if let Err(e) = gphoto2_action(&mut camera, action, &arg, filename.as_deref()) {
            return gphoto2_error(&e);
        }
    }
    if shell {
        return gphoto2_shell(&mut camera, filename.as_deref());
    }
    ExitCode::SUCCESS
}

fn bench(config: &Path) -> Result<()> {
    let config = load(config)?;
    let optics = Optics::new(&config);
    let lights = config.lights as usize;
    let steps = config.turntable_steps;
    let exposures = [0.0005, 0.002, 0.008, 0.032];
    let every_direction = || {
        let mut checksum = 0u64;
        for k in 0..steps {
            let angle = f64::from(k) * config.sweep_deg / f64::from(steps);
            for i in 0..lights {
                let mut levels = vec![0u8; lights];
                levels[i] = 255;
                let radiance = optics.radiance(angle, &levels);
                for &t in &exposures {
                    let frame = reflectrig_sim::sensor::expose(&config, &radiance, optics.view.width, optics.view.height, t, (k as u64) << 16 | i as u64);
                    checksum = checksum.wrapping_add(u64::from(frame.data[frame.data.len() / 2]));
                }
            }
        }
        checksum
    };
    let t = Instant::now();
    let a = every_direction();
    let parallel = t.elapsed().as_secs_f64();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let t = Instant::now();
    let b = pool.install(every_direction);
    let single = t.elapsed().as_secs_f64();
    if a != b {
        bail!("the parallel and single-thread renders differ: not deterministic");
    }
    let n = steps as usize * lights;
    println!("world: {} × {} pixels, scene {}", config.width, config.height, config.scene.name());
    println!("every direction ({n} radiance images, {} exposures each):", exposures.len());
    println!("  {:>8.2} s with {} threads", parallel, rayon::current_num_threads());
    println!("  {:>8.2} s with 1 thread (baseline)", single);
    println!("  {:>8.2} × speed-up; identical frames in both runs", single / parallel);
    Ok(())
}
