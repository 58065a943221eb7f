//! A dry run: the simulated rig started in-process, reached over its pseudo-terminals and
//! its in-process camera exactly as the real rig is reached over USB.

use std::path::Path;
use std::sync::Arc;

use reflectrig_sim::serve::Served;

use tokio::sync::watch;

use super::engine::{Command, PortPaths};
use crate::devices::camera::{check_exposure, Camera, CameraError, Frame, Readout};
use crate::rig::RigConfig;

/// The running world of a dry run; stopping it ends the simulated rig.
pub struct DryRun {
    pub served: Served,
    _dir: tempfile::TempDir,
}

#[derive(Debug, thiserror::Error)]
pub enum DryRunError {
    /// The rig has no simulated world to run.
    #[error("{}: a dry run needs a [simulator] section (see rig-configs/sim.toml)", .0.display())]
    NoSimulator(std::path::PathBuf),
    /// The world could not start (ptys, sockets).
    #[error("cannot start the simulated rig: {0}")]
    Start(#[from] std::io::Error),
}

impl DryRun {
    pub fn start(config: &RigConfig) -> Result<DryRun, DryRunError> {
        let sim = config.simulator.clone().ok_or_else(|| DryRunError::NoSimulator(config.source.clone()))?;
        let dir = tempfile::Builder::new().prefix("reflectrig-dry-run-").tempdir()?;
        let served = Served::start(sim, dir.path())?;
        Ok(DryRun { served, _dir: dir })
    }

    pub fn paths(&self) -> PortPaths {
        let (t, b) = self.served.links();
        PortPaths { turntable: t.display().to_string(), brace: b.display().to_string() }
    }

    pub fn camera(&self) -> SimulatedCamera {
        SimulatedCamera::new(self.served.world.clone())
    }

    /// The config as the controller should use it against this world: waits for physical
    /// processes (a light settling) pass at the world's time scale, as the world's own do.
    pub fn scaled(config: &RigConfig) -> RigConfig {
        let mut scaled = config.clone();
        if let Some(sim) = &config.simulator {
            scaled.brace.settle = config.brace.settle.mul_f64(sim.time_scale);
        }
        scaled
    }

    /// Stores the world's pixel classes in the dataset, for evaluation. Classifying a
    /// large view is seconds of rayon work (9 s for sim.toml's), so it runs on a blocking
    /// thread, off the runtime's, which serve the daemon's API meanwhile. An abort on
    /// `control` stops it, writing nothing: the session then ends at once, as it does when
    /// aborted while its devices start, and a resumed dry run writes the classes.
    pub async fn write_classes(&self, dataset: &Path, control: &watch::Receiver<Command>) -> Result<(), reflectrig_core::image_io::ImageError> {
        let (world, path, control) = (self.served.world.clone(), dataset.join(crate::dataset::CLASSES), control.clone());
        let pixels = world.optics.view.width * world.optics.view.height;
        tracing::info!("classifying the simulated view's {pixels} pixels, for eval's pixel classes");
        let stop = move || *control.borrow() == Command::Abort;
        match tokio::task::spawn_blocking(move || reflectrig_sim::output::write_classes_unless(&path, &world.optics, &stop)).await {
            Ok(written) => written,
            Err(e) => std::panic::resume_unwind(e.into_panic()),
        }
    }
}

/// The simulator's camera, in-process. It tells when each exposure ends, so the rig can
/// switch lights and move on while the frame is read out.
pub struct SimulatedCamera {
    world: Arc<reflectrig_sim::world::World>,
    /// Held by the frame being read out: the sensor takes one frame at a time.
    sensor: Arc<tokio::sync::Semaphore>,
}

impl SimulatedCamera {
    pub fn new(world: Arc<reflectrig_sim::world::World>) -> SimulatedCamera {
        SimulatedCamera { world, sensor: Arc::new(tokio::sync::Semaphore::new(1)) }
    }
}

impl Camera for SimulatedCamera {
    async fn expose(&mut self, exposure_s: f64) -> Result<Readout, CameraError> {
        let sensor = self.sensor.clone().acquire_owned().await.map_err(|e| CameraError::Failed(e.to_string()))?;
        let from_sim = |e: reflectrig_sim::world::CameraError| match e {
            reflectrig_sim::world::CameraError::Busy => CameraError::Busy,
            other => CameraError::Failed(other.to_string()),
        };
        // Setting the shutter and opening it are quick: no frame is rendered yet.
        let used = self.world.set_shutter(exposure_s).map_err(from_sim)?;
        let exposure = self.world.begin_exposure().map_err(from_sim)?;
        // The camera took what its dial said; that frame is of no use.
        check_exposure(exposure_s, used)?;
        tokio::time::sleep_until(tokio::time::Instant::from_std(exposure.ends)).await;
        let (tx, rx) = tokio::sync::oneshot::channel();
        let world = self.world.clone();
        tokio::task::spawn_blocking(move || {
            let frame = world.read_out(exposure);
            drop(sensor);
            let frame = Frame::rgb(frame.width, frame.height, frame.exposure_s, frame.data);
            let _ = tx.send(check_exposure(exposure_s, frame.exposure_s).map(|()| frame));
        });
        Ok(Readout::pending(rx))
    }
}
