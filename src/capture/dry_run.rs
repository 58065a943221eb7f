//! A dry run: the simulated rig started in-process, reached over its pseudo-terminals and
//! its in-process camera exactly as the real rig is reached over USB.

use std::path::Path;

use reflectrig_sim::serve::Served;

use super::engine::PortPaths;
use crate::devices::camera::SimulatedCamera;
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

    /// Stores the world's pixel classes in the dataset, for evaluation.
    pub fn write_classes(&self, dataset: &Path) -> Result<(), String> {
        let path = dataset.join(super::dataset::CLASSES);
        reflectrig_sim::output::write_classes(&path, &self.served.world.optics.view)
    }
}
