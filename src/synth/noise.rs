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
}

/// The SplitMix64 finaliser: a bijective avalanche mix of 64 bits.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A key from several parts (order matters).
pub fn key(parts: &[u64]) -> u64 {
    parts.iter().fold(0x6A09_E667_F3BC_C909, |acc, &p| {
        mix(acc ^ mix(p.wrapping_add(0x9E37_79B9_7F4A_7C15)))
    })
}

/// The commanded angle in whole millidegrees: the frame-noise key, robust to float formatting.
pub fn millidegrees(angle_deg: f64) -> i64 {
    (angle_deg * 1000.0).round() as i64
}

/// A SplitMix64 stream started at a key.
#[derive(Debug, Clone)]
pub struct Stream(u64);

impl Stream {
    /// The stream whose whole output is fixed by `key`.
    pub fn new(key: u64) -> Stream {
        Stream(key)
    }

    /// The next raw 64 bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }

    /// Uniform in `[0, 1)`.
    #[inline]
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    #[inline]
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Two independent standard normal variates (Box-Muller).
    #[inline]
    pub fn gaussian_pair(&mut self) -> (f64, f64) {
        // u1 in (0, 1], so ln(u1) is finite.
        let u1 = ((self.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64;
        let u2 = self.unit();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        (r * c, r * s)
    }

    /// One standard normal variate.
    #[inline]
    pub fn gaussian(&mut self) -> f64 {
        self.gaussian_pair().0
    }

    /// A uniformly distributed unit vector.
    pub fn unit_vector(&mut self) -> nalgebra::Vector3<f64> {
        loop {
            let v = nalgebra::Vector3::new(
                self.uniform(-1.0, 1.0),
                self.uniform(-1.0, 1.0),
                self.uniform(-1.0, 1.0),
            );
            let n = v.norm();
            if n > 1e-3 && n <= 1.0 {
                return v / n;
            }
        }
    }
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
