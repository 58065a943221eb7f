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
    /// The last changes of `lit` (world time, levels after), so that a frame integrates
    /// the lights over its exposure window, whenever its readout asks.
    lit_changes: std::collections::VecDeque<(f64, Vec<u8>)>,
    /// Exposures during which the lights changed (a controller's fault: the frame mixes
    /// two lightings).
    disturbed: u64,
    /// Frames whose readout saw the lights change after their exposure had ended (what a
    /// pipelined controller does, harmlessly).
    changed_in_readout: u64,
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
            grbl: Grbl::new(config.max_rate_deg_per_min, config.acceleration_deg_per_s2, config.time_scale, config.table_start_deg, &config.faults),
            line_brace: LineBrace::new(&config.faults.brace_error_at_command),
            dmx_brace: DmxBrace::default(),
            commanded: vec![0; n],
            lit: vec![0; n],
            lit_changes: std::collections::VecDeque::new(),
            disturbed: 0,
            changed_in_readout: 0,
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
        s.set_lit(self.now(), vec![0; self.config.lights as usize]);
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
        let mut lit = s.lit.clone();
        for i in 0..s.commanded.len() {
            if before[i] == 0 && s.commanded[i] > 0 {
                s.switch_ons[i] += 1;
            }
            let dead = faults.dark_lights.contains(&(i as u32)) && s.switch_ons[i] <= faults.dark_light_tries;
            lit[i] = if dead { 0 } else { s.commanded[i] };
        }
        s.set_lit(self.now(), lit);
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
        let exposure = self.begin_exposure()?;
        Ok(self.read_out(exposure))
    }

    /// Opens the shutter at the current setting. The exposure has ended at
    /// [`Exposure::ends`]; from then on the lights may change without touching the frame,
    /// which [`World::read_out`] delivers after the readout.
    pub fn begin_exposure(&self) -> Result<Exposure, CameraError> {
        let began = Instant::now();
        let began_s = self.now();
        let mut s = self.lock();
        s.captures += 1;
        if self.config.faults.camera_busy_at_capture.contains(&s.captures) {
            return Err(CameraError::Busy);
        }
        let angle = s.grbl.physical_angle(began_s);
        let scale = self.config.time_scale;
        let exposure_s = s.shutter_s;
        Ok(Exposure {
            began_s,
            ends: began + std::time::Duration::from_secs_f64(exposure_s * scale),
            ready: began + std::time::Duration::from_secs_f64((exposure_s + self.config.readout_s) * scale),
            angle,
            lit: s.lit.clone(),
            exposure_s,
        })
    }

    /// Reads an exposure out: waits for its end, integrates the lights over its window,
    /// renders, and returns the frame once the readout time is over (rendering included,
    /// as long as it fits).
    pub fn read_out(&self, exposure: Exposure) -> Frame {
        self.read_out_as(exposure, false)
    }

    /// [`World::read_out`] as a RAW file holds the frame: a Bayer mosaic through the
    /// camera's own filters ([`crate::sensor::expose_mosaic`]).
    pub fn read_out_mosaic(&self, exposure: Exposure) -> Frame {
        self.read_out_as(exposure, true)
    }

    /// Captures one mosaic frame at the current shutter setting; with the capture's number
    /// (from 1), which the faults are keyed on.
    pub fn capture_mosaic_at_shutter(&self) -> Result<(Frame, u64), CameraError> {
        let exposure = self.begin_exposure()?;
        let number = self.lock().captures;
        Ok((self.read_out_mosaic(exposure), number))
    }

    fn read_out_as(&self, exposure: Exposure, mosaic: bool) -> Frame {
        if let Some(left) = exposure.ends.checked_duration_since(Instant::now()) {
            std::thread::sleep(left);
        }
        let ends_s = exposure.began_s + exposure.exposure_s * self.config.time_scale;
        // The lightings the exposure saw, each with its share of the window.
        let mut lightings: Vec<(f64, Vec<u8>)> = vec![(1.0, exposure.lit.clone())];
        let cached = {
            let mut s = self.lock();
            let during: Vec<&(f64, Vec<u8>)> = s.lit_changes.iter().filter(|(t, _)| *t > exposure.began_s && *t < ends_s).collect();
            if !during.is_empty() {
                let window = ends_s - exposure.began_s;
                let mut from = exposure.began_s;
                lightings.clear();
                let mut levels = exposure.lit.clone();
                for (t, next) in during {
                    lightings.push(((t - from) / window, levels));
                    from = *t;
                    levels = next.clone();
                }
                lightings.push(((ends_s - from) / window, levels));
            }
            if lightings.len() > 1 {
                s.disturbed += 1;
            }
            s.radiance.clone()
        };
        let angle_key = (exposure.angle * 1e6).round() as i64 as u64;
        let lit_key = |lit: &[u8]| key(&lit.iter().map(|&l| u64::from(l)).collect::<Vec<_>>());
        let radiance = if let [(_, lit)] = lightings.as_slice() {
            let scene_key = key(&[self.config.seed, angle_key, lit_key(lit)]);
            match cached {
                Some((k, r)) if k == scene_key => (scene_key, r),
                _ => {
                    let r = Arc::new(self.optics.radiance(exposure.angle, lit));
                    self.lock().radiance = Some((scene_key, r.clone()));
                    (scene_key, r)
                }
            }
        } else {
            let mut parts = vec![self.config.seed, angle_key];
            let mut mixed = vec![[0.0f32; 3]; self.optics.view.width * self.optics.view.height];
            for (share, lit) in &lightings {
                parts.extend([share.to_bits(), lit_key(lit)]);
                for (m, r) in mixed.iter_mut().zip(self.optics.radiance(exposure.angle, lit)) {
                    for c in 0..3 {
                        m[c] += *share as f32 * r[c];
                    }
                }
            }
            (key(&parts), Arc::new(mixed))
        };
        let v = &self.optics.view;
        let expose = if mosaic { crate::sensor::expose_mosaic } else { expose };
        let frame = expose(&self.config, &radiance.1, v.width, v.height, exposure.exposure_s, radiance.0);
        if let Some(left) = exposure.ready.checked_duration_since(Instant::now()) {
            std::thread::sleep(left);
        }
        let mut s = self.lock();
        if lightings.len() == 1 && s.lit_changes.iter().any(|(t, _)| *t >= ends_s) {
            s.changed_in_readout += 1;
        }
        frame
    }

    /// How many exposures saw the lights change while the shutter was open.
    pub fn disturbed_exposures(&self) -> u64 {
        self.lock().disturbed
    }

    /// How many frames saw the lights change during their readout (after their exposure).
    pub fn changes_in_readout(&self) -> u64 {
        self.lock().changed_in_readout
    }
}

/// An exposure under way: what the shutter saw open, and when the frame is ready.
#[derive(Debug, Clone)]
pub struct Exposure {
    began_s: f64,
    /// When the shutter closes.
    pub ends: Instant,
    /// When the frame has been read out.
    pub ready: Instant,
    angle: f64,
    lit: Vec<u8>,
    exposure_s: f64,
}

impl State {
    /// Sets the levels really lit, remembering when they changed.
    fn set_lit(&mut self, now: f64, lit: Vec<u8>) {
        if lit != self.lit {
            self.lit_changes.push_back((now, lit.clone()));
            // Older changes than any exposure in flight can still ask for.
            while self.lit_changes.len() > 64 {
                self.lit_changes.pop_front();
            }
            self.lit = lit;
        }
    }
}
