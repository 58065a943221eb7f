//! Adaptive bracketing: which exposure of the bracket to take next, if any.
//!
//! Start in the middle of the bracket. Take a shorter exposure while the shortest taken
//! clips somewhere; take a longer one while more than a few channels are lit but lost in
//! the noise band of the longest taken (above the noise floor, under `WELL_EXPOSED`
//! times it). Channels under the noise floor are unlit (background, shadow) and a longer
//! exposure would not make them anything else, so they do not ask for one.

use crate::capture::hdr::{Levels, Sensor};
use crate::devices::camera::Frame;

/// A channel is well exposed from this many noise floors up.
pub const WELL_EXPOSED: f64 = 10.0;
/// Fraction of channels allowed in the noise band before a longer exposure is taken.
pub const UNDEREXPOSED_FRACTION: f64 = 0.005;

/// The index (into the ascending bracket `exposures`) of the exposure to take next, given
/// the frames taken so far as `(index, frame)`; `None` when the bracket is enough.
pub fn next_exposure(exposures: usize, taken: &[(usize, Frame)], sensor: &Sensor) -> Option<usize> {
    if taken.is_empty() {
        return Some(exposures / 2);
    }
    let (lo, shortest) = taken.iter().min_by_key(|(i, _)| *i).map(|(i, f)| (*i, f))?;
    let (hi, longest) = taken.iter().max_by_key(|(i, _)| *i).map(|(i, f)| (*i, f))?;
    let white = Levels::of(shortest, sensor).white();
    if lo > 0 && shortest.data.iter().any(|&v| f64::from(v) >= white) {
        return Some(lo - 1);
    }
    if hi + 1 < exposures {
        let floor = sensor.noise_floor_dn;
        let levels = Levels::of(longest, sensor);
        let dim = longest
            .data
            .iter()
            .enumerate()
            .filter(|&(k, &v)| {
                let s = f64::from(v) - levels.black(k);
                s >= floor && s < WELL_EXPOSED * floor && f64::from(v) < levels.white()
            })
            .count();
        if dim as f64 > UNDEREXPOSED_FRACTION * longest.data.len() as f64 {
            return Some(hi + 1);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const SENSOR: Sensor = Sensor {
        black_level: 100.0,
        saturation_level: 4000.0,
        noise_floor_dn: 6.0,
        gain: 1.0,
        develop: crate::capture::develop::Develop { demosaic: crate::capture::demosaic::Demosaic::Malvar, color_matrix: None, white_balance: None },
    };

    fn frame(values: Vec<u16>) -> Frame {
        Frame::rgb(values.len() / 3, 1, 1.0, values)
    }

    #[test]
    fn it_starts_in_the_middle_and_stops_when_nothing_clips_and_nothing_is_dim() {
        assert_eq!(next_exposure(4, &[], &SENSOR), Some(2));
        let good = frame(vec![2000; 300]);
        assert_eq!(next_exposure(4, &[(2, good)], &SENSOR), None);
    }

    #[test]
    fn clipping_asks_for_a_shorter_exposure_and_dim_light_for_a_longer_one() {
        let mut clipped = vec![2000u16; 300];
        clipped[5] = 4000;
        assert_eq!(next_exposure(4, &[(2, frame(clipped))], &SENSOR), Some(1));
        // 10 % of the channels lit at 3 noise floors: a longer exposure helps them.
        let dim: Vec<u16> = (0..300).map(|i| if i % 10 == 0 { 118 } else { 2000 }).collect();
        assert_eq!(next_exposure(4, &[(2, frame(dim))], &SENSOR), Some(3));
        // Unlit channels (under the floor) ask for nothing.
        let unlit: Vec<u16> = (0..300).map(|i| if i % 2 == 0 { 101 } else { 2000 }).collect();
        assert_eq!(next_exposure(4, &[(2, frame(unlit))], &SENSOR), None);
    }

    #[test]
    fn it_never_goes_past_either_end_of_the_bracket() {
        let clipped = frame(vec![4000; 30]);
        assert_eq!(next_exposure(4, &[(0, clipped)], &SENSOR), None);
        let dim = frame(vec![118; 30]);
        assert_eq!(next_exposure(4, &[(3, dim)], &SENSOR), None);
    }
}
