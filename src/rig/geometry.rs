//! The rig's direction set: which direction, in the object frame, each sample is lit from.
//!
//! Turntable step k turns the table by α_k = k · sweep / steps; brace light i sits at arc
//! angle β_i = (i + 0.5) · 180° / lights from side A's horizon, so its world direction is
//! (cos β_i, 0, sin β_i). The camera turns with the table, so in the object frame the light
//! is at world direction rotated by −α_k. Sample index n = k · lights + i.

use sha2::{Digest, Sha256};

use super::config::{nominal_light_direction, RigConfig};
use reflectrig_core::sphere::rotate_z;

/// One planned sample: a turntable step and a brace light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub index: usize,
    pub step: u32,
    pub light: u32,
    /// Unit vector toward the light in the object frame.
    pub direction: [f64; 3],
}

/// Every direction the rig lights the object from, in sample order.
#[derive(Debug, Clone, PartialEq)]
pub struct DirectionSet {
    steps: u32,
    lights: u32,
    sweep_deg: f64,
    directions: Vec<[f64; 3]>,
    calibrated: bool,
}

impl DirectionSet {
    /// The nominal directions of a rig with `steps` turntable steps over 180° and `lights`
    /// brace lights, no calibration applied.
    pub fn nominal(steps: u32, lights: u32) -> DirectionSet {
        let world: Vec<[f64; 3]> = (0..lights).map(|i| nominal_light_direction(i, lights)).collect();
        DirectionSet::build(steps, lights, 180.0, &world, false)
    }

    /// The directions of a configured rig, with every calibrated light where the config says.
    pub fn from_config(config: &RigConfig) -> DirectionSet {
        let world: Vec<[f64; 3]> = config.brace.lights.iter().map(|l| l.world_direction).collect();
        let calibrated = config.brace.lights.iter().any(|l| l.calibration_entry.is_some());
        DirectionSet::build(config.rig.turntable_steps, config.rig.lights, config.rig.sweep_deg, &world, calibrated)
    }

    fn build(steps: u32, lights: u32, sweep_deg: f64, world: &[[f64; 3]], calibrated: bool) -> DirectionSet {
        let mut directions = Vec::with_capacity((steps * lights) as usize);
        for k in 0..steps {
            let object_from_world = -(f64::from(k) * sweep_deg / f64::from(steps)).to_radians();
            for w in world {
                directions.push(rotate_z(*w, object_from_world));
            }
        }
        DirectionSet { steps, lights, sweep_deg, directions, calibrated }
    }

    pub fn len(&self) -> usize {
        self.directions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.directions.is_empty()
    }

    pub fn steps(&self) -> u32 {
        self.steps
    }

    pub fn lights(&self) -> u32 {
        self.lights
    }

    pub fn directions(&self) -> &[[f64; 3]] {
        &self.directions
    }

    pub fn sample(&self, index: usize) -> Sample {
        Sample { index, step: (index / self.lights as usize) as u32, light: (index % self.lights as usize) as u32, direction: self.directions[index] }
    }

    pub fn samples(&self) -> impl Iterator<Item = Sample> + '_ {
        (0..self.len()).map(|n| self.sample(n))
    }

    /// Turntable angle of step `k`, in degrees.
    pub fn turntable_deg(&self, step: u32) -> f64 {
        f64::from(step) * self.sweep_deg / f64::from(self.steps)
    }

    /// Number of distinct nominal azimuths (64 on the standard rig).
    pub fn azimuth_count(&self) -> usize {
        2 * self.steps as usize
    }

    /// Number of distinct nominal elevations (20 on the standard rig).
    pub fn elevation_count(&self) -> usize {
        self.lights as usize / 2
    }

    /// Nominal azimuth index j of a sample: its azimuth is j · 180° / steps.
    pub fn azimuth_index(&self, index: usize) -> usize {
        let s = self.sample(index);
        let (steps, k) = (self.steps as usize, s.step as usize);
        if s.light < self.lights / 2 {
            (2 * steps - k) % (2 * steps)
        } else {
            steps - k
        }
    }

    /// Nominal elevation index e of a sample: its elevation is (e + 0.5) · 180° / lights.
    pub fn elevation_index(&self, index: usize) -> usize {
        let light = self.sample(index).light as usize;
        let half = self.lights as usize / 2;
        if light < half {
            light
        } else {
            self.lights as usize - 1 - light
        }
    }

    /// The regular subset: every other azimuth and every other elevation, in sample order
    /// (320 of the standard rig's 1280).
    pub fn regular_subset(&self) -> Vec<usize> {
        (0..self.len()).filter(|&n| self.azimuth_index(n).is_multiple_of(2) && self.elevation_index(n).is_multiple_of(2)).collect()
    }

    /// Whether every direction sits exactly on the nominal grid (no light calibrated),
    /// as grid-based methods such as wavelet interpolation need.
    pub fn is_regular(&self) -> bool {
        !self.calibrated
    }

    /// A stable identifier of this direction set, recorded by every file made from it.
    /// Directions are rounded to 1e-9 first, so that the last bits of `sin`/`cos` do not
    /// change the identity of a rig.
    pub fn hash(&self) -> String {
        hash_lattice(self.steps, self.lights, &self.directions)
    }
}

fn hash_into(mut h: Sha256, directions: &[[f64; 3]]) -> String {
    for d in directions {
        for c in d {
            h.update(((c * 1e9).round() as i64).to_le_bytes());
        }
    }
    h.finalize().iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// The identifier of a list of directions that is not a rig's (an imported `.lp` set).
/// The hash of a rig's direction set: `steps` × `lights` directions, by sample index.
pub fn hash_lattice(steps: u32, lights: u32, directions: &[[f64; 3]]) -> String {
    let mut h = Sha256::new();
    h.update(b"reflectrig direction set v1\n");
    h.update(steps.to_le_bytes());
    h.update(lights.to_le_bytes());
    hash_into(h, directions)
}

pub fn hash_directions(directions: &[[f64; 3]]) -> String {
    let mut h = Sha256::new();
    h.update(b"reflectrig direction list v1\n");
    hash_into(h, directions)
}

#[cfg(test)]
mod tests {
    use super::*;
    use reflectrig_core::sphere::{angle_between, theta_phi};
    use std::collections::BTreeSet;

    fn rig() -> DirectionSet {
        DirectionSet::nominal(32, 40)
    }

    #[test]
    fn the_standard_rig_has_1280_distinct_directions_above_the_horizon() {
        let set = rig();
        assert_eq!(set.len(), 1280);
        for (a, d) in set.directions().iter().enumerate() {
            assert!(d[2] > 0.0, "sample {a} below the horizon");
            assert!((reflectrig_core::sphere::dot(*d, *d) - 1.0).abs() < 1e-12);
            for b in a + 1..set.len() {
                assert!(angle_between(*d, set.directions()[b]) > 1e-3, "{a} and {b} coincide");
            }
        }
    }

    #[test]
    fn sample_index_is_step_times_lights_plus_light() {
        let set = rig();
        let s = set.sample(7 * 40 + 13);
        assert_eq!((s.step, s.light), (7, 13));
        assert_eq!(set.turntable_deg(7), 7.0 * 5.625);
    }

    #[test]
    fn azimuths_are_64_and_5_625_degrees_apart_elevations_20_and_4_5_apart() {
        let set = rig();
        let mut azimuths = BTreeSet::new();
        let mut elevations = BTreeSet::new();
        for n in 0..set.len() {
            let (theta, phi) = theta_phi(set.directions()[n]);
            let j = set.azimuth_index(n);
            let e = set.elevation_index(n);
            let az = phi.to_degrees();
            let el = 90.0 - theta.to_degrees();
            assert!(((az - j as f64 * 5.625 + 180.0).rem_euclid(360.0) - 180.0).abs() < 1e-9, "n={n}: {az} vs j={j}");
            assert!((el - (e as f64 + 0.5) * 4.5).abs() < 1e-9, "n={n}: {el} vs e={e}");
            azimuths.insert(j);
            elevations.insert(e);
        }
        assert_eq!(azimuths.len(), 64);
        assert_eq!(elevations.len(), 20);
        // Each (azimuth, elevation) pair is lit exactly once.
        let pairs: BTreeSet<_> = (0..set.len()).map(|n| (set.azimuth_index(n), set.elevation_index(n))).collect();
        assert_eq!(pairs.len(), 1280);
    }

    #[test]
    fn the_regular_subset_is_every_other_azimuth_and_elevation() {
        let set = rig();
        let subset = set.regular_subset();
        assert_eq!(subset.len(), 320);
        let az: BTreeSet<_> = subset.iter().map(|&n| set.azimuth_index(n)).collect();
        let el: BTreeSet<_> = subset.iter().map(|&n| set.elevation_index(n)).collect();
        assert_eq!(az, (0..64).step_by(2).collect());
        assert_eq!(el, (0..20).step_by(2).collect());
    }

    #[test]
    fn the_hash_is_stable_and_tells_direction_sets_apart() {
        assert_eq!(rig().hash(), rig().hash());
        assert_eq!(rig().hash().len(), 16);
        assert_ne!(rig().hash(), DirectionSet::nominal(16, 40).hash());
        assert_ne!(rig().hash(), DirectionSet::nominal(32, 20).hash());
        // Pinned: a change here changes the identity of every file made before it.
        assert_eq!(rig().hash(), PINNED_RIG_HASH);
    }

    const PINNED_RIG_HASH: &str = "574801cc053cfe29";
}
