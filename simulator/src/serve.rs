//! The running world: both serial ports on pseudo-terminals and the camera socket, in
//! threads of their own, until shut down. `reflectrig-sim serve` runs one of these, and a
//! controller's dry run starts one in-process.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::camera_socket::CameraSocket;
use crate::config::SimConfig;
use crate::port::{Device, Port};
use crate::world::World;

pub struct Served {
    pub world: Arc<World>,
    pub turntable: Port,
    pub brace: Port,
    pub camera: CameraSocket,
    stop: Arc<AtomicBool>,
}

impl Served {
    /// Starts the world. Its links (`turntable`, `brace`) and `camera.sock` go in `dir`.
    pub fn start(config: SimConfig, dir: &Path) -> std::io::Result<Served> {
        std::fs::create_dir_all(dir)?;
        let world = World::new(config);
        let stop = Arc::new(AtomicBool::new(false));
        let turntable = Port::spawn(world.clone(), Device::Turntable, dir.join("turntable"), stop.clone())?;
        let brace = Port::spawn(world.clone(), Device::Brace, dir.join("brace"), stop.clone())?;
        let camera = CameraSocket::spawn(world.clone(), dir.join("camera.sock"), stop.clone())?;
        Ok(Served { world, turntable, brace, camera, stop })
    }

    /// The three lines `serve` prints first.
    pub fn announcement(&self) -> String {
        format!("turntable: {}\nbrace: {}\ncamera: {}\n", self.turntable.first_path.display(), self.brace.first_path.display(), self.camera.path.display())
    }

    pub fn links(&self) -> (PathBuf, PathBuf) {
        (self.turntable.link.clone(), self.brace.link.clone())
    }

    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.turntable.join();
        self.brace.join();
        self.camera.join();
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        self.shutdown();
    }
}
