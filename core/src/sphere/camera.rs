//! The camera's frame: image right, image up, and toward the camera. The RTI tools (PTM,
//! HSH, the web viewers, `.lp` files) express light directions in it; the rig's samples
//! are in the object frame (+z up), so every export turns them into it.
//!
//! The camera stands on the turntable and looks at the object along `-camera`; its image
//! rows are horizontal (no roll), which is how the simulator's view is traced and how a
//! camera on a level mount sees the object.

use super::dot;

/// A rotation from the object frame to a camera's frame: rows are image right, image up
/// and the unit vector toward the camera, a right-handed orthonormal basis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraFrame {
    pub right: [f64; 3],
    pub up: [f64; 3],
    pub camera: [f64; 3],
}

impl CameraFrame {
    /// The frame of directions that are already in the camera's frame (an `.lp` file's:
    /// x image right, y image up, z toward the camera).
    pub const IDENTITY: CameraFrame = CameraFrame { right: [1.0, 0.0, 0.0], up: [0.0, 1.0, 0.0], camera: [0.0, 0.0, 1.0] };

    /// The frame of a level camera at unit direction `camera` from the object. A camera
    /// looking straight down has no horizontal to keep: its image right is then +y.
    pub fn looking_from(camera: [f64; 3]) -> CameraFrame {
        let horizontal = (camera[0] * camera[0] + camera[1] * camera[1]).sqrt();
        let right = if horizontal < 1e-9 { [0.0, 1.0, 0.0] } else { normalize([-camera[1], camera[0], 0.0]) };
        // right × (−camera): image up, so that right × up = camera.
        let up = [right[1] * -camera[2] - right[2] * -camera[1], right[2] * -camera[0] - right[0] * -camera[2], right[0] * -camera[1] - right[1] * -camera[0]];
        CameraFrame { right, up, camera }
    }

    /// `object_direction` (object frame) in the camera's frame.
    pub fn camera_from_object(&self, object_direction: [f64; 3]) -> [f64; 3] {
        [dot(self.right, object_direction), dot(self.up, object_direction), dot(self.camera, object_direction)]
    }

    /// `camera_direction` (camera frame) back in the object frame.
    pub fn object_from_camera(&self, camera_direction: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|k| self.right[k] * camera_direction[0] + self.up[k] * camera_direction[1] + self.camera[k] * camera_direction[2])
    }
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = dot(v, v).sqrt();
    v.map(|c| c / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_level_camera_sees_the_turntable_axis_as_image_up_tilted_back() {
        let el = 35f64.to_radians();
        let frame = CameraFrame::looking_from([el.cos(), 0.0, el.sin()]);
        // On the horizon, +y of the object is the image's right for a camera on +x.
        let right = frame.camera_from_object([0.0, 1.0, 0.0]);
        assert!((right[0] - 1.0).abs() < 1e-12, "{right:?}");
        // The turntable axis leans toward the image's top.
        let axis = frame.camera_from_object([0.0, 0.0, 1.0]);
        assert!((axis[1] - el.cos()).abs() < 1e-12 && (axis[2] - el.sin()).abs() < 1e-12, "{axis:?}");
    }

    #[test]
    fn the_frame_is_a_right_handed_rotation_and_turns_back() {
        for camera in [[0.3, -0.4, 0.866], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.6, 0.8, 0.0]] {
            let c = super::super::unit(camera).unwrap();
            let f = CameraFrame::looking_from(c);
            let cross = [f.right[1] * f.up[2] - f.right[2] * f.up[1], f.right[2] * f.up[0] - f.right[0] * f.up[2], f.right[0] * f.up[1] - f.right[1] * f.up[0]];
            for k in 0..3 {
                assert!((cross[k] - c[k]).abs() < 1e-12, "{camera:?}");
            }
            assert!(dot(f.right, f.up).abs() < 1e-12 && (dot(f.up, f.up) - 1.0).abs() < 1e-12);
            let d = super::super::unit([0.2, 0.7, -0.1]).unwrap();
            let back = f.object_from_camera(f.camera_from_object(d));
            assert!((0..3).all(|k| (back[k] - d[k]).abs() < 1e-12));
        }
    }
}
