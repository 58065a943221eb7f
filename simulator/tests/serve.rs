//! `reflectrig-sim serve` as a lab would meet it: three lines announcing the ports, an
//! ordinary serial client talking to each device, the gphoto2 stand-in taking a frame,
//! and a clean exit on SIGTERM.

mod common;

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::{repo, Client};

struct Server {
    child: std::process::Child,
    lines: Vec<String>,
    _dir: tempfile::TempDir,
    dir: PathBuf,
}

impl Server {
    fn start() -> Server {
        let dir = tempfile::tempdir().unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_reflectrig-sim"))
            .args(["serve", "--config"])
            .arg(repo().join("rig-configs/sim-small.toml"))
            .arg("--dir")
            .arg(dir.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let lines = (0..3)
            .map(|_| {
                let mut l = String::new();
                out.read_line(&mut l).unwrap();
                l.trim_end().to_string()
            })
            .collect();
        let path = dir.path().to_path_buf();
        Server { child, lines, _dir: dir, dir: path }
    }

    fn value(&self, name: &str) -> PathBuf {
        let prefix = format!("{name}: ");
        PathBuf::from(self.lines.iter().find_map(|l| l.strip_prefix(&prefix)).unwrap_or_else(|| panic!("no {name} in {:?}", self.lines)))
    }

    fn terminate(mut self) -> std::process::ExitStatus {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.child.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
        self.child.wait().unwrap()
    }
}

#[test]
fn serve_announces_its_ports_and_an_ordinary_client_drives_both_devices() {
    let server = Server::start();
    assert!(server.lines[0].starts_with("turntable: /dev/pts/"), "{:?}", server.lines);
    assert!(server.lines[1].starts_with("brace: /dev/pts/"), "{:?}", server.lines);
    assert!(server.lines[2].starts_with("camera: "), "{:?}", server.lines);

    let mut table = Client::open(&server.value("turntable"));
    table.send(b"?");
    let report = table.expect(Duration::from_secs(5), |l| l.starts_with('<'));
    assert!(report.starts_with("<Idle|MPos:0.000,0.000,0.000|FS:0,0"), "{report}");
    assert_eq!(table.ask("G90 G0 X90\n"), "ok");
    assert_eq!(table.ask("G4 P0.01\n"), "ok");
    table.send(b"?");
    let report = table.expect(Duration::from_secs(5), |l| l.starts_with('<'));
    assert!(report.starts_with("<Idle|MPos:90.000,0.000,0.000|"), "{report}");

    let mut brace = Client::open(&server.value("brace"));
    assert_eq!(brace.ask("ID?\n"), "BRACE 40 reflectrig-sim-1.0");
    assert_eq!(brace.ask("L 12 255\n"), "OK L 12 255");
    assert_eq!(brace.ask("OFF\n"), "OK OFF");

    // The stable links point at the same devices.
    assert_eq!(std::fs::read_link(server.dir.join("turntable")).unwrap(), server.value("turntable"));
    assert!(server.terminate().success());
}

fn gphoto2(socket: &std::path::Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_reflectrig-sim")).arg("gphoto2").arg("--socket").arg(socket).args(args).output().unwrap()
}

#[test]
fn the_gphoto2_stand_in_sets_the_shutter_reads_it_back_and_downloads_a_16_bit_frame() {
    let server = Server::start();
    let socket = server.value("camera");
    let out_dir = tempfile::tempdir().unwrap();
    let file = out_dir.path().join("frame.png");
    let out = gphoto2(
        &socket,
        &[
            "--set-config-value",
            "shutterspeed=1/250",
            "--get-config",
            "shutterspeed",
            "--capture-image-and-download",
            "--filename",
            file.to_str().unwrap(),
            "--force-overwrite",
        ],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("Current: 1/250"), "{stdout}");
    assert!(stdout.contains(&format!("Saving file as {}", file.display())), "{stdout}");
    let image = image::open(&file).unwrap();
    assert_eq!((image.width(), image.height()), (48, 36));
    assert!(matches!(image, image::DynamicImage::ImageRgb16(_)));

    let tiff = out_dir.path().join("frame.tif");
    let out = gphoto2(&socket, &["--capture-image-and-download", "--filename", tiff.to_str().unwrap()]);
    assert!(out.status.success());
    assert!(matches!(image::open(&tiff).unwrap(), image::DynamicImage::ImageRgb16(_)));

    let out = gphoto2(&socket, &["--set-config-value", "iso=100"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("*** Error"));
    assert!(server.terminate().success());
}

#[test]
fn gphoto2_without_a_camera_fails_as_gphoto2_does() {
    let out = gphoto2(std::path::Path::new("/nonexistent/camera.sock"), &["--capture-image-and-download"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("*** Error (-105"));
}

#[test]
fn render_writes_one_exr_per_sliver_azimuth_and_the_class_mask() {
    let out = tempfile::tempdir().unwrap();
    let status = Command::new(env!("CARGO_BIN_EXE_reflectrig-sim"))
        .args(["render", "--config"])
        .arg(repo().join("rig-configs/sim-small.toml"))
        .args(["--light", "sliver", "--azimuths", "16", "--width", "11.25", "--out"])
        .arg(out.path())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let mut names: Vec<String> = std::fs::read_dir(out.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    names.sort();
    assert_eq!(names.len(), 17, "{names:?}");
    assert_eq!(names[0], "classes.png");
    assert_eq!(names[1], "frame_0000.exr");
    assert_eq!(names[16], "frame_0015.exr");
    let classes = image::open(out.path().join("classes.png")).unwrap().to_luma8();
    assert_eq!(classes.dimensions(), (48, 36));
    assert!(classes.pixels().all(|p| [0, 85, 170, 255].contains(&p.0[0])));
}

/// `render` took `dir:THETA,PHI` where `relight` takes `dir:THETA:PHI`, so the ground truth
/// of a relit frame needed its lighting written another way.
#[test]
fn render_takes_a_directional_light_as_relight_writes_it() {
    let render = |light: &str, out: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_reflectrig-sim"))
            .args(["render", "--config"])
            .arg(repo().join("rig-configs/sim-small.toml"))
            .args(["--light", light, "--out"])
            .arg(out)
            .output()
            .unwrap()
    };
    let out = tempfile::tempdir().unwrap();
    let said = render("dir:30:45", out.path());
    assert!(said.status.success(), "{}", String::from_utf8_lossy(&said.stderr));
    assert!(out.path().join("frame_0000.exr").exists() && !out.path().join("frame_0001.exr").exists());
    let refused = tempfile::tempdir().unwrap();
    let said = render("dir:30,45", refused.path());
    assert!(!said.status.success());
    assert!(String::from_utf8_lossy(&said.stderr).contains("dir:THETA:PHI"), "{}", String::from_utf8_lossy(&said.stderr));
}
