//! How long the hardware itself needs for a capture, summed from the config's timings:
//! turntable moves (trapezoidal profile at GRBL's $110 rate and $120 acceleration), light
//! settle times, exposures and readouts, one after another. It is the estimate
//! `check-config` prints and what the capture engine's own overhead is measured against;
//! the engine overlaps each bracket's last readout with the next light's switching and
//! settling, so a capture can take less.

use std::time::Duration;

use super::config::RigConfig;

/// Time for a GRBL axis to travel `distance` degrees from rest to rest.
pub fn move_time(distance_deg: f64, rate_deg_per_s: f64, accel_deg_per_s2: f64) -> Duration {
    let d = distance_deg.abs();
    if d == 0.0 {
        return Duration::ZERO;
    }
    // Distance to reach full rate and stop again.
    let ramp = rate_deg_per_s * rate_deg_per_s / accel_deg_per_s2;
    let seconds = if d >= ramp { d / rate_deg_per_s + rate_deg_per_s / accel_deg_per_s2 } else { 2.0 * (d / accel_deg_per_s2).sqrt() };
    Duration::from_secs_f64(seconds)
}

/// The hardware's own time for a whole capture, part by part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HardwareTime {
    pub moves: Duration,
    pub settles: Duration,
    pub exposures: Duration,
    pub readouts: Duration,
    /// Of that, what a full bracket's last readout can overlap: the next light's settling
    /// and the table's move before it.
    pub overlapped: Duration,
}

impl HardwareTime {
    /// Every part one after another.
    pub fn total(&self) -> Duration {
        self.moves + self.settles + self.exposures + self.readouts
    }

    /// The least a capture can take when each bracket's last readout overlaps the way to
    /// the next sample, as the capture engine does.
    pub fn pipelined(&self) -> Duration {
        self.total().saturating_sub(self.overlapped)
    }
}

/// The hardware time of a full-bracket capture: one dark bracket, then every light of
/// every step in plan order (table from 0° forward one step at a time). Adaptive
/// bracketing can only take less.
pub fn hardware_time(config: &RigConfig) -> HardwareTime {
    let t = &config.turntable;
    let step_deg = config.rig.sweep_deg / f64::from(config.rig.turntable_steps);
    let one_move = move_time(step_deg, t.max_rate_deg_per_s, t.acceleration_deg_per_s2);
    let moves = one_move * (config.rig.turntable_steps - 1);
    let samples = config.rig.turntable_steps * config.rig.lights;
    let brackets = samples + 1;
    let bracket: Duration = config.camera.exposures.iter().sum();
    let frames = brackets * config.camera.exposures.len() as u32;
    let (settle, readout) = (config.brace.settle, config.camera.readout);
    // Between samples at one step, the readout overlaps the settling; before a move, the
    // move too. Only a bracket of two or more frames has a last frame to overlap.
    let overlapped = if config.camera.exposures.len() > 1 {
        let at_step = samples - config.rig.turntable_steps;
        readout.min(settle) * at_step + readout.min(settle + one_move) * (config.rig.turntable_steps - 1)
    } else {
        Duration::ZERO
    };
    HardwareTime { moves, settles: settle * samples, exposures: bracket * brackets, readouts: readout * frames, overlapped }
}

/// `1 h 02 min`, `3 min 05 s`, `12.5 s`.
pub fn human_duration(d: Duration) -> String {
    let s = d.as_secs_f64();
    if s >= 3600.0 {
        let m = (s / 60.0).round() as u64;
        format!("{} h {:02} min", m / 60, m % 60)
    } else if s >= 60.0 {
        let r = s.round() as u64;
        format!("{} min {:02} s", r / 60, r % 60)
    } else {
        format!("{s:.1} s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_move_cruises_and_a_short_one_never_reaches_full_rate() {
        // 30°/s, 10°/s²: ramps take 3 s and 45° in all.
        let long = move_time(90.0, 30.0, 10.0).as_secs_f64();
        assert!((long - (3.0 + 3.0)).abs() < 1e-9);
        let short = move_time(10.0, 30.0, 10.0).as_secs_f64();
        assert!((short - 2.0).abs() < 1e-9);
        // Continuous where the two profiles meet, at d = v²/a.
        let below = move_time(90.0 - 1e-9, 30.0, 10.0).as_secs_f64();
        assert!((below - long).abs() < 1e-6);
        assert_eq!(move_time(0.0, 30.0, 10.0), Duration::ZERO);
    }
}
