//! The running world through its wires: what the camera sees, how time passes, and every
//! fault the world can inject, each deterministic given its seed.

mod common;

use std::time::{Duration, Instant};

use common::{sim_small_text, Client};
use reflectrig_sim::config::SimConfig;
use reflectrig_sim::serve::Served;
use reflectrig_sim::world::CameraError;

fn config(extra: &str) -> SimConfig {
    let mut text = sim_small_text();
    text.push('\n');
    text.push_str(extra);
    SimConfig::parse(&text).unwrap().unwrap()
}

fn start(extra: &str) -> (Served, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    (Served::start(config(extra), dir.path()).unwrap(), dir)
}

fn mean(frame: &reflectrig_sim::sensor::Frame) -> f64 {
    frame.data.iter().map(|&v| f64::from(v)).sum::<f64>() / frame.data.len() as f64
}

/// Waits until `link` points somewhere other than `first`: the port came back.
fn wait_for_new_pty(link: &std::path::Path, first: &std::path::Path) -> std::path::PathBuf {
    let t0 = Instant::now();
    loop {
        assert!(t0.elapsed() < Duration::from_secs(5), "the port never came back");
        match std::fs::read_link(link) {
            Ok(p) if p != first => return p,
            _ => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

fn clients(served: &Served) -> (Client, Client) {
    let (t, b) = served.links();
    let mut table = Client::open(&t);
    table.expect(Duration::from_secs(5), |l| l.starts_with("Grbl 1.1h"));
    (table, Client::open(&b))
}

#[test]
fn the_camera_sees_the_lights_that_are_on_at_the_moment_of_exposure() {
    let (served, _dir) = start("");
    let (_table, mut brace) = clients(&served);
    let dark = served.world.capture(0.008).unwrap();
    assert_eq!(brace.ask("L 10 255\n"), "OK L 10 255");
    let lit = served.world.capture(0.008).unwrap();
    assert!(served.world.any_light_on());
    assert_eq!(brace.ask("OFF\n"), "OK OFF");
    let dark_again = served.world.capture(0.008).unwrap();
    let black = f64::from(served.world.config.black_level);
    assert!((mean(&dark) - black).abs() < 2.0, "dark frame mean {} vs black {black}", mean(&dark));
    assert!(mean(&lit) > mean(&dark) + 100.0, "lit {} dark {}", mean(&lit), mean(&dark));
    assert_eq!(dark, dark_again, "the same state gives the same frame");
    assert!(!served.world.any_light_on());
}

#[test]
fn the_camera_sees_the_table_where_it_physically_is_and_frames_repeat_bit_for_bit() {
    let (served, _dir) = start("");
    let (mut table, mut brace) = clients(&served);
    brace.ask("L 3 255\n");
    let at_0 = served.world.capture(0.008).unwrap();
    table.ask("G90 G0 X45\n");
    assert_eq!(table.ask("G4 P0.01\n"), "ok");
    let at_45 = served.world.capture(0.008).unwrap();
    assert_ne!(at_0, at_45);
    // A new world in the same state takes the very same frame: noise has no history.
    let (again, _dir2) = start("");
    let (mut t2, mut b2) = clients(&again);
    b2.ask("L 3 255\n");
    t2.ask("G90 G0 X45\n");
    t2.ask("G4 P0.01\n");
    assert_eq!(again.world.capture(0.008).unwrap(), at_45);
}

#[test]
fn moves_take_the_time_the_config_says_times_the_time_scale() {
    // 90° at 30°/s and 20°/s² takes 4.5 s; at time scale 0.1, 0.45 s.
    let dir = tempfile::tempdir().unwrap();
    let text = sim_small_text().replace("time_scale = 0.0", "time_scale = 0.1");
    let served = Served::start(SimConfig::parse(&text).unwrap().unwrap(), dir.path()).unwrap();
    let (mut table, _brace) = clients(&served);
    let t0 = Instant::now();
    assert_eq!(table.ask("G90 G0 X90\n"), "ok");
    table.send(b"?");
    assert!(table.expect(Duration::from_secs(5), |l| l.starts_with('<')).starts_with("<Run|"));
    assert_eq!(table.ask("G4 P0.01\n"), "ok");
    let took = t0.elapsed().as_secs_f64();
    assert!(took >= 0.45, "the move answered after {took} s, before its 0.45 s");
    assert!(took < 5.0, "the move took {took} s");
    let exposure = Instant::now();
    served.world.capture(0.032).unwrap();
    // Exposure 0.032 s + readout 0.05 s, times 0.1.
    assert!(exposure.elapsed().as_secs_f64() >= 0.0082);
}

#[test]
fn dropped_and_garbled_bytes_are_deterministic_given_the_seed() {
    let run = |seed: u64| {
        let (served, _dir) = start(&format!("[simulator.faults]\nseed = {seed}\ndrop_rate = 0.05\ngarble_rate = 0.05\n"));
        let (t, _) = served.links();
        let mut table = Client::open(&t);
        for _ in 0..40 {
            table.send(b"?");
        }
        table.read_for(Duration::from_secs(2))
    };
    let clean: Vec<u8> = {
        let (served, _dir) = start("");
        let (t, _) = served.links();
        let mut table = Client::open(&t);
        for _ in 0..40 {
            table.send(b"?");
        }
        table.read_for(Duration::from_secs(2))
    };
    let (a, b, c) = (run(7), run(7), run(8));
    assert_eq!(a, b, "same seed, same faults");
    assert_ne!(a, c, "another seed, other faults");
    assert_ne!(a, clean);
    assert!(a.len() < clean.len(), "some bytes are dropped");
}

#[test]
fn a_delayed_reply_arrives_late() {
    let (served, _dir) = start("[simulator.faults]\ndelay_rate = 1.0\ndelay_s = 0.4\n");
    let (_, b) = served.links();
    let mut brace = Client::open(&b);
    let t0 = Instant::now();
    assert_eq!(brace.ask("ID?\n"), "BRACE 40 reflectrig-sim-1.0");
    assert!(t0.elapsed() >= Duration::from_millis(400));
}

#[test]
fn a_vanished_port_comes_back_as_a_new_pty_behind_the_same_link_and_the_controller_rebooted() {
    let (served, _dir) = start("[simulator.faults]\nvanish_at_command = [2]\nvanish_s = 0.3\n");
    let (link, _) = served.links();
    let first = std::fs::read_link(&link).unwrap();
    let (mut table, _brace) = clients(&served);
    assert_eq!(table.ask("G90 G0 X30\n"), "ok");
    table.send(b"G4 P0\n");
    // The link goes, then comes back pointing at a new pty.
    let t0 = Instant::now();
    let second = wait_for_new_pty(&link, &first);
    assert!(t0.elapsed() >= Duration::from_millis(250));
    let mut again = Client::open(&second);
    again.expect(Duration::from_secs(5), |l| l.starts_with("Grbl 1.1h"));
    again.send(b"?");
    let report = again.expect(Duration::from_secs(5), |l| l.starts_with('<'));
    assert!(report.contains("MPos:0.000"), "the position is lost: {report}");
    assert!((served.world.snapshot().0 - 30.0).abs() < 1e-9, "the table itself did not move");
}

#[test]
fn an_injected_alarm_interrupts_a_move_and_locks_the_controller() {
    let text = sim_small_text().replace("time_scale = 0.0", "time_scale = 0.05") + "\n[simulator.faults]\nalarm_at_move = [1]\n";
    let dir = tempfile::tempdir().unwrap();
    let served = Served::start(SimConfig::parse(&text).unwrap().unwrap(), dir.path()).unwrap();
    let (mut table, _brace) = clients(&served);
    assert_eq!(table.ask("G90 G0 X90\n"), "ok");
    table.send(b"G4 P0.01\n");
    assert_eq!(table.expect(Duration::from_secs(5), |l| !l.is_empty()), "ALARM:1");
    assert_eq!(table.ask("G0 X10\n"), "error:9");
    assert_eq!(table.ask("$H\n"), "ok");
}

#[test]
fn an_injected_reset_answers_a_move_with_the_banner() {
    let (served, _dir) = start("[simulator.faults]\nreset_at_move = [1]\n");
    let (mut table, _brace) = clients(&served);
    table.send(b"G90 G0 X10\n");
    assert_eq!(table.expect(Duration::from_secs(5), |l| !l.is_empty()), "Grbl 1.1h ['$' for help]");
}

#[test]
fn an_injected_brace_error_answers_err() {
    let (served, _dir) = start("[simulator.faults]\nbrace_error_at_command = [2]\n");
    let (_table, mut brace) = clients(&served);
    assert_eq!(brace.ask("L 1 255\n"), "OK L 1 255");
    assert_eq!(brace.ask("L 2 255\n"), "ERR 5 LED driver fault");
    assert_eq!(brace.ask("L 2 255\n"), "OK L 2 255");
}

#[test]
fn a_busy_camera_fails_one_capture_and_then_works() {
    let (served, _dir) = start("[simulator.faults]\ncamera_busy_at_capture = [1]\n");
    assert_eq!(served.world.capture(0.008), Err(CameraError::Busy));
    assert!(served.world.capture(0.008).is_ok());
}

#[test]
fn a_camera_that_ignores_the_exposure_says_what_it_really_took() {
    let (served, _dir) = start("[simulator.faults]\nignore_exposure_at_capture = [2]\n");
    assert_eq!(served.world.capture(0.008).unwrap().exposure_s, 0.008);
    assert_eq!(served.world.capture(0.032).unwrap().exposure_s, 0.008);
    assert_eq!(served.world.capture(0.032).unwrap().exposure_s, 0.032);
}

#[test]
fn a_dark_light_stays_off_the_first_time_and_comes_on_the_next() {
    let (served, _dir) = start("[simulator.faults]\ndark_lights = [4]\ndark_light_tries = 1\n");
    let (_table, mut brace) = clients(&served);
    let dark = served.world.capture(0.008).unwrap();
    assert_eq!(brace.ask("L 4 255\n"), "OK L 4 255", "a dead LED does not say so");
    assert_eq!(served.world.capture(0.008).unwrap(), dark);
    brace.ask("OFF\n");
    brace.ask("L 4 255\n");
    assert!(mean(&served.world.capture(0.008).unwrap()) > mean(&dark) + 100.0);
}

#[test]
fn the_dmx_brace_takes_frames_and_answers_nothing() {
    let text = sim_small_text().replace("protocol = \"line\"", "protocol = \"enttec-dmx\"");
    let dir = tempfile::tempdir().unwrap();
    let served = Served::start(SimConfig::parse(&text).unwrap().unwrap(), dir.path()).unwrap();
    let (_, b) = served.links();
    let mut brace = Client::open(&b);
    let mut levels = vec![0u8; 40];
    levels[7] = 200;
    brace.send(&reflectrig_sim::firmware::brace::dmx_frame(&levels));
    assert!(brace.read_for(Duration::from_millis(300)).is_empty());
    let t0 = Instant::now();
    while !served.world.any_light_on() {
        assert!(t0.elapsed() < Duration::from_secs(5));
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(served.world.snapshot().1[7], 200);
    brace.send(&reflectrig_sim::firmware::brace::dmx_frame(&[0; 40]));
    let t0 = Instant::now();
    while served.world.any_light_on() {
        assert!(t0.elapsed() < Duration::from_secs(5));
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn directions_the_camera_blocks_are_dark_in_every_pixel_of_the_scene() {
    let world = reflectrig_sim::world::World::new(config(""));
    let cam = world.optics.view.camera;
    for p in 0..world.optics.pixels() {
        assert_eq!(world.optics.reflectance(p, cam), [0.0; 3]);
    }
}

#[test]
fn the_brace_port_can_vanish_too() {
    let (served, _dir) = start("[simulator.faults]\nvanish_at_command = [1]\nvanish_port = \"brace\"\nvanish_s = 0.2\n");
    let (_, link) = served.links();
    let first = std::fs::read_link(&link).unwrap();
    let mut brace = Client::open(&link);
    brace.send(b"ID?\n");
    let second = wait_for_new_pty(&link, &first);
    assert_eq!(Client::open(&second).ask("ID?\n"), "BRACE 40 reflectrig-sim-1.0");
}

#[test]
fn a_frame_integrates_the_lights_over_its_exposure_and_not_its_readout() {
    let text = sim_small_text().replace("time_scale = 0.0", "time_scale = 1.0");
    let world = reflectrig_sim::world::World::new(SimConfig::parse(&text).unwrap().unwrap());
    let black = f64::from(world.config.black_level);
    world.set_shutter(0.2).unwrap();
    let lit = |world: &reflectrig_sim::world::World| assert_eq!(world.brace_feed(b"L 20 255\n"), b"OK L 20 255\n");
    let off = |world: &reflectrig_sim::world::World| assert_eq!(world.brace_feed(b"OFF\n"), b"OK OFF\n");

    lit(&world);
    let steady = world.read_out(world.begin_exposure().unwrap());
    // Switched off once the shutter has closed: the very same frame.
    let exposure = world.begin_exposure().unwrap();
    std::thread::sleep(exposure.ends.saturating_duration_since(Instant::now()) + Duration::from_millis(5));
    off(&world);
    assert_eq!(world.read_out(exposure), steady);
    assert_eq!((world.disturbed_exposures(), world.changes_in_readout()), (0, 1));

    // Switched off halfway through the exposure: about half the light.
    lit(&world);
    let exposure = world.begin_exposure().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    off(&world);
    let halved = world.read_out(exposure);
    assert_eq!(world.disturbed_exposures(), 1);
    let share = (mean(&halved) - black) / (mean(&steady) - black);
    assert!((0.3..0.7).contains(&share), "{share}");
}
