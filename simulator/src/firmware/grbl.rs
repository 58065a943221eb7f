//! The turntable's controller: the subset of GRBL 1.1h that a rotary axis uses, byte for
//! byte as the real firmware writes it (DESIGN.md, devices and protocols).
//!
//! A pure state machine: bytes in through [`Grbl::feed`], time passed in as seconds of a
//! monotonic clock, bytes out through [`Grbl::take_output`]. Moves follow a trapezoidal
//! profile at `$110` and `$120`, stretched by the world's time scale (0: instant). The
//! physical angle of the table is kept apart from the position GRBL reports, so a reset
//! that loses the position leaves the table where it physically is.

use std::collections::VecDeque;

use crate::config::Faults;

pub const BANNER: &[u8] = b"\r\nGrbl 1.1h ['$' for help]\r\n";
const UNLOCK_HINT: &[u8] = b"[MSG:'$H'|'$X' to unlock]\r\n";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    Idle,
    Run,
    Hold,
    Home,
    Alarm,
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    from: f64,
    to: f64,
    start: f64,
    duration: f64,
    /// The `n`-th move since start-up, 1-based, for fault injection.
    number: u64,
    homing: bool,
}

/// Where a line waits: `G4` and `$H` answer `ok` only once the planner has emptied.
#[derive(Debug, Clone, Copy)]
enum Blocked {
    Dwell { seconds: f64, since: Option<f64> },
    Homing,
}

#[derive(Debug, Clone)]
pub struct Grbl {
    rate_deg_per_s: f64,
    accel_deg_per_s2: f64,
    time_scale: f64,
    state: State,
    /// Physical angle of the table, degrees, when no motion is under way.
    physical: f64,
    /// Reported position = physical − offset. A reset that loses the position changes it.
    offset: f64,
    absolute: bool,
    motion: Option<Motion>,
    planner: VecDeque<f64>,
    blocked: Option<Blocked>,
    pending_lines: VecDeque<Vec<u8>>,
    line: Vec<u8>,
    out: Vec<u8>,
    moves: u64,
    reports: u64,
    held_at: Option<f64>,
    alarm_at_move: Vec<u64>,
    reset_at_move: Vec<u64>,
}

/// Seconds of a rest-to-rest move of `d` degrees.
pub fn move_seconds(d: f64, rate: f64, accel: f64) -> f64 {
    let d = d.abs();
    if d == 0.0 {
        return 0.0;
    }
    if d >= rate * rate / accel {
        d / rate + rate / accel
    } else {
        2.0 * (d / accel).sqrt()
    }
}

/// Fraction of a move's distance covered after `f` of its time (trapezoid or triangle).
fn progress(m: &Motion, t: f64, rate: f64, accel: f64) -> f64 {
    if m.duration <= 0.0 || t >= m.duration {
        return 1.0;
    }
    let d = (m.to - m.from).abs();
    // Work in unscaled time.
    let total = move_seconds(d, rate, accel);
    let t = t / m.duration * total;
    let ramp_t = (rate / accel).min(total / 2.0);
    let v = accel * ramp_t;
    let s = if t < ramp_t {
        0.5 * accel * t * t
    } else if t < total - ramp_t {
        0.5 * accel * ramp_t * ramp_t + v * (t - ramp_t)
    } else {
        let r = total - t;
        d - 0.5 * accel * r * r
    };
    (s / d).clamp(0.0, 1.0)
}

impl Grbl {
    /// A controller just powered on and announcing itself, its table standing at
    /// `physical_deg` from the home switch. Homing is enabled (`$22=1`, so `$H` works)
    /// without the init lock, so it boots Idle, as GRBL built without `HOMING_INIT_LOCK`
    /// does; alarms (a limit, a reset in motion) still lock it.
    pub fn new(max_rate_deg_per_min: f64, accel_deg_per_s2: f64, time_scale: f64, physical_deg: f64, faults: &Faults) -> Grbl {
        let mut g = Grbl {
            rate_deg_per_s: max_rate_deg_per_min / 60.0,
            accel_deg_per_s2,
            time_scale,
            state: State::Alarm,
            physical: physical_deg,
            // A controller that has just booted counts from wherever the table stands.
            offset: physical_deg,
            absolute: true,
            motion: None,
            planner: VecDeque::new(),
            blocked: None,
            pending_lines: VecDeque::new(),
            line: Vec::new(),
            out: Vec::new(),
            moves: 0,
            reports: 0,
            held_at: None,
            alarm_at_move: faults.alarm_at_move.clone(),
            reset_at_move: faults.reset_at_move.clone(),
        };
        g.boot(false);
        g
    }

    fn boot(&mut self, locked: bool) {
        self.out.extend_from_slice(BANNER);
        if locked {
            self.out.extend_from_slice(UNLOCK_HINT);
            self.state = State::Alarm;
        } else {
            self.state = State::Idle;
        }
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// Bytes written since the last call.
    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    /// The table's physical angle at time `now`, degrees.
    pub fn physical_angle(&self, now: f64) -> f64 {
        match &self.motion {
            Some(m) => {
                let t = self.held_at.unwrap_or(now) - m.start;
                let f = progress(m, t, self.rate_deg_per_s, self.accel_deg_per_s2);
                m.from + (m.to - m.from) * f
            }
            None => self.physical,
        }
    }

    /// The position GRBL reports (machine position of X).
    pub fn reported_position(&self, now: f64) -> f64 {
        self.physical_angle(now) - self.offset
    }

    /// When the machine next changes by itself (a move or dwell ends), if it will.
    pub fn next_event(&self) -> Option<f64> {
        if self.held_at.is_some() {
            return None;
        }
        let motion_end = self.motion.map(|m| m.start + m.duration);
        let dwell_end = match self.blocked {
            Some(Blocked::Dwell { seconds, since: Some(s) }) => Some(s + seconds * self.time_scale),
            _ => None,
        };
        match (motion_end, dwell_end) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// One byte from the host at time `now`.
    pub fn feed(&mut self, byte: u8, now: f64) {
        self.advance(now);
        match byte {
            b'?' => self.status_report(now),
            0x18 => self.soft_reset(now),
            b'!' => self.feed_hold(now),
            b'~' => self.cycle_start(now),
            b'\n' => {
                let line = std::mem::take(&mut self.line);
                self.pending_lines.push_back(line);
                self.run_lines(now);
            }
            b'\r' => {}
            // GRBL's line buffer holds 80 characters; longer lines overflow.
            _ if self.line.len() < 255 => self.line.push(byte),
            _ => {}
        }
    }

    /// Lets time pass: ends moves and dwells, starts the next planned move.
    pub fn advance(&mut self, now: f64) {
        loop {
            if self.held_at.is_some() {
                return;
            }
            if let Some(m) = self.motion {
                let t = now - m.start;
                if !m.homing && self.alarm_at_move.contains(&m.number) && t >= m.duration / 2.0 {
                    // A hard limit trips halfway: motion stops dead, the position is lost.
                    self.alarm_at_move.retain(|&n| n != m.number);
                    self.physical = self.physical_angle(m.start + m.duration / 2.0);
                    self.motion = None;
                    self.planner.clear();
                    self.blocked = None;
                    self.pending_lines.clear();
                    self.state = State::Alarm;
                    self.out.extend_from_slice(b"ALARM:1\r\n");
                    return;
                }
                if t < m.duration {
                    return;
                }
                self.physical = m.to;
                self.motion = None;
                if m.homing {
                    self.offset = 0.0;
                    self.physical = 0.0;
                }
                let end = m.start + m.duration;
                if let Some(target) = self.planner.pop_front() {
                    self.start_motion(target, end, false);
                    continue;
                }
                self.state = State::Idle;
                match &mut self.blocked {
                    Some(Blocked::Homing) => {
                        self.blocked = None;
                        self.out.extend_from_slice(b"ok\r\n");
                        self.run_lines(now);
                        continue;
                    }
                    Some(Blocked::Dwell { since, .. }) if since.is_none() => *since = Some(end),
                    _ => {}
                }
            }
            if let Some(Blocked::Dwell { seconds, since }) = self.blocked {
                let since = since.unwrap_or(now);
                self.blocked = Some(Blocked::Dwell { seconds, since: Some(since) });
                if now - since >= seconds * self.time_scale {
                    self.blocked = None;
                    self.out.extend_from_slice(b"ok\r\n");
                    self.run_lines(now);
                    continue;
                }
            }
            return;
        }
    }

    fn start_motion(&mut self, target_reported: f64, now: f64, homing: bool) {
        let from = self.physical;
        let to = if homing { 0.0 } else { target_reported + self.offset };
        let duration = move_seconds(to - from, self.rate_deg_per_s, self.accel_deg_per_s2) * self.time_scale;
        if !homing {
            self.moves += 1;
        }
        self.motion = Some(Motion { from, to, start: now, duration, number: self.moves, homing });
        self.state = if homing { State::Home } else { State::Run };
    }

    fn run_lines(&mut self, now: f64) {
        while self.blocked.is_none() {
            let Some(line) = self.pending_lines.pop_front() else { return };
            self.execute(&line, now);
        }
    }

    fn reply(&mut self, text: &str) {
        self.out.extend_from_slice(text.as_bytes());
        self.out.extend_from_slice(b"\r\n");
    }

    fn execute(&mut self, raw: &[u8], now: f64) {
        let text: String = String::from_utf8_lossy(raw).chars().filter(|c| !c.is_whitespace()).collect::<String>().to_ascii_uppercase();
        if text.is_empty() {
            return self.reply("ok");
        }
        if let Some(cmd) = text.strip_prefix('$') {
            return self.system_command(cmd, now);
        }
        if self.state == State::Alarm {
            // G-code is locked out in alarm.
            return self.reply("error:9");
        }
        self.gcode(&text, now);
    }

    fn system_command(&mut self, cmd: &str, now: f64) {
        match cmd {
            "" => self.reply("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]\r\nok"),
            "I" => self.reply("[VER:1.1h.20190825:]\r\n[OPT:V,15,128]\r\nok"),
            "$" => {
                let settings = format!(
                    "$0=10\r\n$1=25\r\n$20=0\r\n$21=0\r\n$22=1\r\n$23=0\r\n$100=1.000\r\n$110={:.3}\r\n$120={:.3}\r\n$130=360.000\r\nok",
                    self.rate_deg_per_s * 60.0,
                    self.accel_deg_per_s2
                );
                self.reply(&settings)
            }
            "X" => {
                if self.state == State::Alarm {
                    self.state = State::Idle;
                    self.reply("[MSG:Caution: Unlocked]\r\nok");
                } else {
                    self.reply("ok");
                }
            }
            "H" => {
                if matches!(self.state, State::Run | State::Hold | State::Home) {
                    return self.reply("error:8");
                }
                self.start_motion(0.0, now, true);
                self.blocked = Some(Blocked::Homing);
                self.advance(now);
            }
            "G" => self.reply(&format!("[GC:G0 G54 G17 G21 {} G94 M5 M9 T0 F0 S0]\r\nok", if self.absolute { "G90" } else { "G91" })),
            _ => {
                if let Some((key, value)) = cmd.split_once('=') {
                    match (key, value.parse::<f64>()) {
                        ("110", Ok(v)) if v > 0.0 => self.rate_deg_per_s = v / 60.0,
                        ("120", Ok(v)) if v > 0.0 => self.accel_deg_per_s2 = v,
                        (_, Ok(_)) if key.parse::<u32>().is_ok() => {}
                        _ => return self.reply("error:3"),
                    }
                    return self.reply("ok");
                }
                self.reply("error:3")
            }
        }
    }

    fn gcode(&mut self, text: &str, now: f64) {
        let mut words = Vec::new();
        let bytes = text.as_bytes();
        let mut i = 0;
        while i < bytes.len() {
            let letter = bytes[i] as char;
            if !letter.is_ascii_alphabetic() {
                return self.reply("error:1");
            }
            let start = i + 1;
            i = start;
            while i < bytes.len() && (bytes[i].is_ascii_digit() || bytes[i] == b'.' || bytes[i] == b'-' || bytes[i] == b'+') {
                i += 1;
            }
            match text[start..i].parse::<f64>() {
                Ok(v) => words.push((letter, v)),
                Err(_) => return self.reply("error:2"),
            }
        }
        let mut motion = None;
        let mut dwell = None;
        let mut x = None;
        let mut p = None;
        for (letter, v) in words {
            match (letter, v) {
                ('G', g) if g == 0.0 || g == 1.0 => motion = Some(g),
                ('G', 4.0) => dwell = Some(()),
                ('G', 90.0) => self.absolute = true,
                ('G', 91.0) => self.absolute = false,
                ('G', g) if g == 21.0 || g == 94.0 || g == 54.0 || g == 17.0 => {}
                ('G', _) => return self.reply("error:20"),
                ('X', v) => x = Some(v),
                ('P', v) => p = Some(v),
                ('F', _) => {}
                ('Y' | 'Z', _) => {}
                ('M', m) if m == 0.0 || m == 2.0 || m == 30.0 => {}
                _ => return self.reply("error:20"),
            }
        }
        if dwell.is_some() {
            let Some(seconds) = p else { return self.reply("error:28") };
            if seconds < 0.0 {
                return self.reply("error:28");
            }
            self.blocked = Some(Blocked::Dwell { seconds, since: None });
            return self.advance(now);
        }
        if let Some(target) = x {
            if motion.is_none() && !matches!(self.state, State::Idle | State::Run) {
                return self.reply("error:9");
            }
            let last = self.planner.back().copied().unwrap_or(match &self.motion {
                Some(m) => m.to - self.offset,
                None => self.physical - self.offset,
            });
            let target = if self.absolute { target } else { last + target };
            if self.reset_at_move.contains(&(self.moves + 1)) {
                // A brown-out just as the move starts: the controller reboots, the line is lost.
                self.reset_at_move.retain(|&n| n != self.moves + 1);
                self.moves += 1;
                return self.lose_position(now, false);
            }
            if self.motion.is_none() && self.held_at.is_none() {
                self.start_motion(target, now, false);
            } else {
                self.planner.push_back(target);
            }
        }
        self.reply("ok")
    }

    /// A reboot that forgets where the table is: it reports 0 wherever it stands.
    fn lose_position(&mut self, now: f64, locked: bool) {
        self.physical = self.physical_angle(now);
        self.offset = self.physical;
        self.motion = None;
        self.planner.clear();
        self.blocked = None;
        self.pending_lines.clear();
        self.line.clear();
        self.held_at = None;
        self.absolute = true;
        self.boot(locked);
    }

    /// Power cycle or USB reconnect: as a spontaneous reset.
    pub fn power_cycle(&mut self, now: f64) {
        self.lose_position(now, false);
    }

    fn soft_reset(&mut self, now: f64) {
        let moving = self.motion.is_some();
        if moving {
            // Reset during motion: GRBL cannot vouch for the position.
            self.out.extend_from_slice(b"ALARM:3\r\n");
            self.lose_position(now, true);
        } else {
            self.planner.clear();
            self.blocked = None;
            self.pending_lines.clear();
            self.line.clear();
            self.absolute = true;
            let was_alarm = self.state == State::Alarm;
            self.out.extend_from_slice(BANNER);
            if was_alarm {
                self.out.extend_from_slice(UNLOCK_HINT);
            } else {
                self.state = State::Idle;
            }
        }
    }

    fn feed_hold(&mut self, now: f64) {
        if self.motion.is_some() && self.held_at.is_none() {
            self.held_at = Some(now);
            self.state = State::Hold;
        }
    }

    fn cycle_start(&mut self, now: f64) {
        if let (Some(at), Some(m)) = (self.held_at, self.motion) {
            // Resume where it stopped, as a fresh move to the same target.
            self.physical = self.physical_angle(at);
            self.held_at = None;
            self.motion = None;
            let target = m.to - self.offset;
            self.moves -= 1;
            self.start_motion(target, now, m.homing);
        }
    }

    fn status_report(&mut self, now: f64) {
        let state = match self.state {
            State::Idle => "Idle",
            State::Run => "Run",
            State::Hold => "Hold:0",
            State::Home => "Home",
            State::Alarm => "Alarm",
        };
        let rate = if self.state == State::Run || self.state == State::Home { self.rate_deg_per_s * 60.0 } else { 0.0 };
        let mut report = format!("<{state}|MPos:{:.3},0.000,0.000|FS:{rate:.0},0", self.reported_position(now));
        // Real GRBL adds work offsets and overrides every few reports, in varying order.
        match self.reports % 10 {
            0 => report.push_str("|WCO:0.000,0.000,0.000"),
            1 => report.push_str("|Ov:100,100,100"),
            _ => {}
        }
        report.push('>');
        self.reports += 1;
        self.reply(&report);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grbl(time_scale: f64) -> Grbl {
        Grbl::new(1800.0, 20.0, time_scale, 0.0, &Faults::default())
    }

    fn send(g: &mut Grbl, s: &str, now: f64) -> String {
        for &b in s.as_bytes() {
            g.feed(b, now);
        }
        String::from_utf8(g.take_output()).unwrap()
    }

    #[test]
    fn it_boots_idle_with_the_real_banner_and_an_alarm_locks_it_until_unlocked() {
        let mut g = grbl(1.0);
        assert_eq!(g.take_output(), b"\r\nGrbl 1.1h ['$' for help]\r\n");
        assert_eq!(send(&mut g, "$X\n", 0.0), "ok\r\n");
        assert_eq!(send(&mut g, "G90 G0 X10\n", 0.0), "ok\r\n");
        send(&mut g, "\u{18}", 0.1);
        assert_eq!(send(&mut g, "G0 X10\n", 0.2), "error:9\r\n");
        assert_eq!(send(&mut g, "$X\n", 0.3), "[MSG:Caution: Unlocked]\r\nok\r\n");
        assert_eq!(send(&mut g, "G0 X10\n", 0.4), "ok\r\n");
    }

    #[test]
    fn status_reports_are_byte_exact_and_carry_optional_fields() {
        let mut g = grbl(0.0);
        g.take_output();
        assert_eq!(send(&mut g, "?", 0.0), "<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n");
        assert_eq!(send(&mut g, "?", 0.0), "<Idle|MPos:0.000,0.000,0.000|FS:0,0|Ov:100,100,100>\r\n");
        assert_eq!(send(&mut g, "?", 0.0), "<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n");
        assert_eq!(send(&mut g, "$I\n", 0.0), "[VER:1.1h.20190825:]\r\n[OPT:V,15,128]\r\nok\r\n");
    }

    #[test]
    fn a_move_takes_its_trapezoid_and_g4_answers_when_the_table_stops() {
        let mut g = grbl(1.0);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        assert_eq!(send(&mut g, "G90 G0 X90\n", 0.0), "ok\r\n");
        // 90° at 30°/s and 20°/s²: 1.5 s ramps, 45 − 22.5 = 67.5° at cruise: 4.5 s in all.
        let total = move_seconds(90.0, 30.0, 20.0);
        assert!((total - 4.5).abs() < 1e-12);
        assert_eq!(send(&mut g, "G4 P0.01\n", 0.1), "");
        assert!(send(&mut g, "?", 2.0).starts_with("<Run|MPos:"));
        let mid = g.reported_position(2.25);
        assert!((mid - 45.0).abs() < 1e-9, "halfway in time is halfway in angle: {mid}");
        g.advance(4.5);
        assert_eq!(g.take_output(), b"");
        g.advance(4.52);
        assert_eq!(g.take_output(), b"ok\r\n");
        assert!(send(&mut g, "?", 4.6).starts_with("<Idle|MPos:90.000,0.000,0.000|FS:0,0"));
    }

    #[test]
    fn homing_moves_the_table_to_zero_and_answers_when_done() {
        let mut g = grbl(0.0);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        send(&mut g, "G0 X30\n", 0.0);
        assert_eq!(send(&mut g, "$H\n", 0.0), "ok\r\n");
        assert_eq!(g.physical_angle(0.0), 0.0);
        assert_eq!(g.state(), State::Idle);
    }

    #[test]
    fn a_soft_reset_answers_with_the_banner_and_keeps_an_idle_position() {
        let mut g = grbl(0.0);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        send(&mut g, "G0 X20\n", 0.0);
        assert_eq!(send(&mut g, "\u{18}", 1.0), "\r\nGrbl 1.1h ['$' for help]\r\n");
        assert!((g.reported_position(1.0) - 20.0).abs() < 1e-12);
    }

    #[test]
    fn a_reset_during_a_move_raises_alarm_3_and_loses_the_position() {
        let mut g = grbl(1.0);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        send(&mut g, "G0 X90\n", 0.0);
        let out = send(&mut g, "\u{18}", 2.25);
        assert_eq!(out, "ALARM:3\r\n\r\nGrbl 1.1h ['$' for help]\r\n[MSG:'$H'|'$X' to unlock]\r\n");
        assert!((g.physical_angle(3.0) - 45.0).abs() < 1e-9);
        assert_eq!(g.reported_position(3.0), 0.0);
    }

    #[test]
    fn errors_match_grbl_codes() {
        let mut g = grbl(0.0);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        assert_eq!(send(&mut g, "G5 X1\n", 0.0), "error:20\r\n");
        assert_eq!(send(&mut g, "G0 X1.2.3\n", 0.0), "error:2\r\n");
        assert_eq!(send(&mut g, "G4\n", 0.0), "error:28\r\n");
        assert_eq!(send(&mut g, "$Q\n", 0.0), "error:3\r\n");
        assert_eq!(send(&mut g, "\n", 0.0), "ok\r\n");
    }

    #[test]
    fn feed_hold_stops_the_table_and_cycle_start_finishes_the_move() {
        let mut g = grbl(1.0);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        send(&mut g, "G0 X90\n", 0.0);
        send(&mut g, "!", 2.25);
        assert!(send(&mut g, "?", 10.0).starts_with("<Hold:0|MPos:45.000"));
        send(&mut g, "~", 10.0);
        g.advance(100.0);
        assert_eq!(g.reported_position(100.0), 90.0);
        assert_eq!(g.state(), State::Idle);
    }

    #[test]
    fn injected_alarm_stops_the_move_halfway() {
        let faults = Faults { alarm_at_move: vec![2], ..Faults::default() };
        let mut g = Grbl::new(1800.0, 20.0, 1.0, 0.0, &faults);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        send(&mut g, "G0 X10\n", 0.0);
        g.advance(10.0);
        send(&mut g, "G0 X100\n", 10.0);
        g.advance(20.0);
        assert_eq!(g.take_output(), b"ALARM:1\r\n");
        assert_eq!(g.state(), State::Alarm);
        assert!(g.physical_angle(20.0) > 10.0 && g.physical_angle(20.0) < 100.0);
    }

    #[test]
    fn injected_reset_reboots_before_the_move_and_loses_the_position() {
        let faults = Faults { reset_at_move: vec![2], ..Faults::default() };
        let mut g = Grbl::new(1800.0, 20.0, 0.0, 0.0, &faults);
        g.take_output();
        send(&mut g, "$X\n", 0.0);
        send(&mut g, "G0 X5\n", 0.0);
        send(&mut g, "G4 P0\n", 0.0);
        // Move 2 never happens: the banner instead of `ok`, and the table reports 0 at 5°.
        assert_eq!(send(&mut g, "G0 X10\n", 0.0), "\r\nGrbl 1.1h ['$' for help]\r\n");
        assert_eq!(g.reported_position(0.0), 0.0);
        assert_eq!(g.physical_angle(0.0), 5.0);
        assert_eq!(send(&mut g, "$H\n", 0.0), "ok\r\n");
        assert_eq!(g.physical_angle(0.0), 0.0);
    }

    #[test]
    fn a_table_left_off_home_reports_zero_at_boot_and_homing_takes_the_move_back() {
        let mut g = Grbl::new(1800.0, 20.0, 1.0, 150.0, &Faults::default());
        g.take_output();
        assert!(send(&mut g, "?", 0.0).starts_with("<Idle|MPos:0.000"));
        assert_eq!(send(&mut g, "$H\n", 0.0), "");
        // 150° at 30°/s with 20°/s² ramps: 6.5 s.
        g.advance(6.0);
        assert!(g.take_output().is_empty() && g.physical_angle(6.0) > 0.0);
        g.advance(6.6);
        assert_eq!(g.take_output(), b"ok\r\n");
        assert_eq!((g.physical_angle(6.6), g.reported_position(6.6)), (0.0, 0.0));
    }
}
