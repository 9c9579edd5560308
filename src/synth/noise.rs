//! Counter-based pseudo-random numbers: every random quantity of a synthetic scene is a pure
//! function of a key (the scene seed, a domain tag, and e.g. the lamp height, the commanded angle
//! and the pixel), never of the order in which things are computed. That is what makes a frame
//! rendered through the simulated rig byte-identical to the same frame from `btfrig synth`.

/// Domain tags keep the streams of different purposes independent for the same seed.
pub mod domain {
    /// Per-frame image noise.
    pub const FRAME: u64 = 0x4652_414d_4500_0001;
    /// Albedo cells, specular field, glaze regions.
    pub const TEXTURE: u64 = 0x5445_5854_5552_0002;
    /// Reflection parameters (rho) of the true bases.
    pub const BASES: u64 = 0x4241_5345_5300_0003;
    /// The true calibration offset.
    pub const CALIBRATION: u64 = 0x4341_4c49_4200_0004;
    /// The range finder's error field, white noise, holes and spikes.
    pub const RANGE: u64 = 0x5241_4e47_4500_0005;
    /// The further exposures of a bracket (the first keeps the frame's own noise).
    pub const BRACKET: u64 = 0x4252_4143_4b00_0006;
}

pub use crate::rng::mix;

/// A SplitMix64 stream started at a key: the crate's one generator ([`crate::rng`]).
pub use crate::rng::SplitMix64 as Stream;

/// A key from several parts (order matters).
pub fn key(parts: &[u64]) -> u64 {
    parts.iter().fold(0x6A09_E667_F3BC_C909, |acc, &p| {
        mix(acc ^ mix(p.wrapping_add(crate::rng::GOLDEN)))
    })
}

/// The commanded angle in whole millidegrees: the frame-noise key, robust to float formatting.
pub fn millidegrees(angle_deg: f64) -> i64 {
    (angle_deg * 1000.0).round() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussians_have_unit_variance_and_keys_differ() {
        let mut s = Stream::new(key(&[1, domain::FRAME]));
        let n = 200_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n / 2 {
            let (a, b) = s.gaussian_pair();
            sum += a + b;
            sq += a * a + b * b;
        }
        let mean = sum / n as f64;
        let var = sq / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
        assert_ne!(key(&[1, 2]), key(&[2, 1]));
        assert_ne!(key(&[1, 2]), key(&[1, 3]));
        assert_eq!(millidegrees(-85.0), -85_000);
        assert_eq!(millidegrees(2.4999999), 2_500);
    }
}
