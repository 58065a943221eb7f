//! Deterministic noise: a counter-based generator (SplitMix64 over a hashed key).
//!
//! Every random number of the world is a pure function of a key (scene seed, what the
//! world looks like, exposure, pixel, channel), never the next value of a stream, so a
//! frame taken again after a crash or a retry is the same frame bit for bit. It is written
//! here rather than taken from a crate because its output must never change with a
//! dependency's version: datasets compare byte for byte across builds.

/// SplitMix64's finaliser: a good 64-bit mix.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hashes a sequence of words into one key.
pub fn key(words: &[u64]) -> u64 {
    words.iter().fold(0x005E_ED0F_5EED_u64, |h, &w| mix(h ^ mix(w)))
}

/// A short stream of numbers drawn from one key.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(key: u64) -> Rng {
        Rng { state: key }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.state)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln is finite
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_key_gives_the_same_numbers() {
        let a: Vec<u64> = (0..5).scan(Rng::new(key(&[1, 2, 3])), |r, _| Some(r.next_u64())).collect();
        let b: Vec<u64> = (0..5).scan(Rng::new(key(&[1, 2, 3])), |r, _| Some(r.next_u64())).collect();
        assert_eq!(a, b);
        assert_ne!(key(&[1, 2, 3]), key(&[1, 2, 4]));
        assert_ne!(key(&[1, 2]), key(&[2, 1]));
        // Pinned: a change here changes every simulated dataset.
        assert_eq!(key(&[1, 2, 3]), 0x6a43_f49e_48e6_7891);
    }

    #[test]
    fn normals_have_zero_mean_and_unit_variance() {
        let mut r = Rng::new(42);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.01, "{var}");
    }
}
