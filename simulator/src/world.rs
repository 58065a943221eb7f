//! The simulated world as one shared, thread-safe thing: the turntable's controller, the
//! brace and its lights, and the camera, all on one monotonic clock.
//!
//! Port threads feed it the bytes the controller sends; the camera captures what it shows
//! at the moment of exposure (the table's physical angle, the lights really lit). Faults
//! that belong to a device (a light that stays dark, a busy camera, an ignored exposure)
//! are injected here; faults of the wire are injected by the ports.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use crate::config::{BraceWire, SimConfig};
use crate::firmware::brace::{DmxBrace, LineBrace};
use crate::firmware::grbl::Grbl;
use crate::optics::Optics;
use crate::rng::key;
use crate::sensor::{expose, Frame};

/// Why a capture failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CameraError {
    /// The camera was busy (still writing its last frame): try again.
    #[error("camera busy (I/O in progress)")]
    Busy,
    /// An exposure time the camera cannot take.
    #[error("exposure {0} s is not one the camera can take")]
    BadExposure(String),
}

struct State {
    grbl: Grbl,
    line_brace: LineBrace,
    dmx_brace: DmxBrace,
    /// Levels the brace is driving, as commanded.
    commanded: Vec<u8>,
    /// Levels really lit: a dead light stays dark whatever it is told.
    lit: Vec<u8>,
    switch_ons: Vec<u32>,
    captures: u64,
    shutter_s: f64,
    radiance: Option<(u64, Arc<Vec<[f32; 3]>>)>,
}

pub struct World {
    pub config: SimConfig,
    pub optics: Optics,
    clock: Instant,
    state: Mutex<State>,
}

impl World {
    pub fn new(config: SimConfig) -> Arc<World> {
        let optics = Optics::new(&config);
        let n = config.lights as usize;
        let state = State {
            grbl: Grbl::new(config.max_rate_deg_per_min, config.acceleration_deg_per_s2, config.time_scale, &config.faults),
            line_brace: LineBrace::new(&config.faults.brace_error_at_command),
            dmx_brace: DmxBrace::default(),
            commanded: vec![0; n],
            lit: vec![0; n],
            switch_ons: vec![0; n],
            captures: 0,
            shutter_s: 1.0 / 60.0,
            radiance: None,
        };
        Arc::new(World { config, optics, clock: Instant::now(), state: Mutex::new(state) })
    }

    /// Seconds on the world's clock.
    pub fn now(&self) -> f64 {
        self.clock.elapsed().as_secs_f64()
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic in one port thread must not take the world down with it.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Bytes from the controller to the turntable; returns what the turntable answers.
    pub fn turntable_feed(&self, bytes: &[u8]) -> Vec<u8> {
        let now = self.now();
        let mut s = self.lock();
        for &b in bytes {
            s.grbl.feed(b, now);
        }
        s.grbl.take_output()
    }

    /// Lets the turntable's time pass; returns what it says and when it next will.
    pub fn turntable_poll(&self) -> (Vec<u8>, Option<f64>) {
        let now = self.now();
        let mut s = self.lock();
        s.grbl.advance(now);
        (s.grbl.take_output(), s.grbl.next_event())
    }

    /// The turntable's controller loses power (its USB port vanished) and boots again.
    pub fn turntable_power_cycle(&self) {
        let now = self.now();
        self.lock().grbl.power_cycle(now);
    }

    /// The brace loses power (its USB port vanished): every light off, input forgotten.
    pub fn brace_power_cycle(&self) {
        let mut s = self.lock();
        s.line_brace.reboot();
        s.dmx_brace = DmxBrace::default();
        s.commanded.iter_mut().for_each(|l| *l = 0);
        s.lit.iter_mut().for_each(|l| *l = 0);
    }

    /// Bytes from the controller to the brace; returns its replies (none for DMX).
    pub fn brace_feed(&self, bytes: &[u8]) -> Vec<u8> {
        let mut guard = self.lock();
        let s = &mut *guard;
        let before = s.commanded.clone();
        for &b in bytes {
            match self.config.brace_wire {
                BraceWire::Line => s.line_brace.feed(b, &mut s.commanded),
                BraceWire::EnttecDmx => s.dmx_brace.feed(b, &mut s.commanded),
            }
        }
        let faults = &self.config.faults;
        for i in 0..s.commanded.len() {
            if before[i] == 0 && s.commanded[i] > 0 {
                s.switch_ons[i] += 1;
            }
            let dead = faults.dark_lights.contains(&(i as u32)) && s.switch_ons[i] <= faults.dark_light_tries;
            s.lit[i] = if dead { 0 } else { s.commanded[i] };
        }
        s.line_brace.take_output()
    }

    /// The table's physical angle (degrees) and the levels really lit, right now.
    pub fn snapshot(&self) -> (f64, Vec<u8>) {
        let now = self.now();
        let s = self.lock();
        (s.grbl.physical_angle(now), s.lit.clone())
    }

    /// Whether any light of the brace is being driven.
    pub fn any_light_on(&self) -> bool {
        self.lock().commanded.iter().any(|&l| l > 0)
    }

    /// Sets the exposure the next capture takes, as the camera's shutter dial. Returns the
    /// setting in force afterwards: a camera that ignores the request keeps the old one.
    pub fn set_shutter(&self, exposure_s: f64) -> Result<f64, CameraError> {
        if !(exposure_s.is_finite() && exposure_s > 0.0 && exposure_s <= 3600.0) {
            return Err(CameraError::BadExposure(exposure_s.to_string()));
        }
        let mut s = self.lock();
        let next = s.captures + 1;
        if !self.config.faults.ignore_exposure_at_capture.contains(&next) {
            s.shutter_s = exposure_s;
        }
        Ok(s.shutter_s)
    }

    pub fn shutter(&self) -> f64 {
        self.lock().shutter_s
    }

    /// Sets the shutter and captures: the in-process camera. The frame says the exposure
    /// it really had.
    pub fn capture(&self, exposure_s: f64) -> Result<Frame, CameraError> {
        self.set_shutter(exposure_s)?;
        self.capture_at_shutter()
    }

    /// Captures one frame at the current shutter setting. It takes the exposure and the
    /// readout, times the time scale, in real time (rendering included, as long as it fits).
    pub fn capture_at_shutter(&self) -> Result<Frame, CameraError> {
        let began = Instant::now();
        let now = self.now();
        let (angle, lit, exposure_s, cached) = {
            let mut s = self.lock();
            s.captures += 1;
            if self.config.faults.camera_busy_at_capture.contains(&s.captures) {
                return Err(CameraError::Busy);
            }
            (s.grbl.physical_angle(now), s.lit.clone(), s.shutter_s, s.radiance.clone())
        };
        let scene_key = key(&[
            self.config.seed,
            (angle * 1e6).round() as i64 as u64,
            key(&lit.iter().map(|&l| u64::from(l)).collect::<Vec<_>>()),
        ]);
        let radiance = match cached {
            Some((k, r)) if k == scene_key => r,
            _ => {
                let r = Arc::new(self.optics.radiance(angle, &lit));
                self.lock().radiance = Some((scene_key, r.clone()));
                r
            }
        };
        let v = &self.optics.view;
        let frame = expose(&self.config, &radiance, v.width, v.height, exposure_s, scene_key);
        // The frame is ready after exposure and readout, however long rendering it took.
        let real = std::time::Duration::from_secs_f64((exposure_s + self.config.readout_s) * self.config.time_scale);
        if let Some(left) = real.checked_sub(began.elapsed()) {
            std::thread::sleep(left);
        }
        Ok(frame)
    }
}
