//! The one pseudo-random generator of btfrig: SplitMix64 (Steele, Lea and Flood, "Fast
//! splittable pseudorandom number generators", OOPSLA 2014). Small, seeded, and its whole
//! stream is a pure function of the start state, which is what the synthetic scenes need (a
//! frame's noise is keyed by scene seed, height and angle; see `synth::noise`), what the
//! derivative tests need (fixed test points) and what the simulated firmware's fault dice need
//! (a run is reproducible from `--seed`).
//!
//! Not for secrets: scan ids and tokens come from the kernel (`/dev/urandom`).
//!
//! Architecture Invariant: no I/O and no global state; the streams are pinned by the tests
//! below and by the synthetic sessions' frame checksums (`tests/synth.rs`).

/// The golden-ratio increment of SplitMix64 (2^64 / φ, odd).
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// The SplitMix64 finaliser: a bijective avalanche mix of 64 bits.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A SplitMix64 stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitMix64(u64);

/// 2^53, the number of distinct doubles in `[0, 1)` a 53-bit mantissa gives.
const TWO_53: f64 = (1u64 << 53) as f64;

impl SplitMix64 {
    /// The stream whose whole output is fixed by `state` (any value, 0 included).
    pub const fn new(state: u64) -> SplitMix64 {
        SplitMix64(state)
    }

    /// The next raw 64 bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN);
        mix(self.0)
    }

    /// Uniform in `[0, 1)`: the top 53 bits.
    #[inline]
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / TWO_53
    }

    /// Uniform in the open interval `(0, 1)` (the midpoints of [`Self::unit`]'s grid), for
    /// logarithms.
    #[inline]
    pub fn open_unit(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / TWO_53
    }

    /// Uniform in `[lo, hi)`.
    #[inline]
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in `0..n` (`0` when `n` is 0). The modulo bias is below 2^-40 for the small `n`
    /// it is used with (fault dice).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Two independent standard normal variates (Box-Muller).
    #[inline]
    pub fn gaussian_pair(&mut self) -> (f64, f64) {
        // u1 in (0, 1], so ln(u1) is finite.
        let u1 = ((self.next_u64() >> 11) + 1) as f64 / TWO_53;
        let u2 = self.unit();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        (r * c, r * s)
    }

    /// One standard normal variate (the first of a pair; the second is discarded).
    #[inline]
    pub fn gaussian(&mut self) -> f64 {
        self.gaussian_pair().0
    }

    /// A uniformly distributed unit vector (rejection from the cube; vectors shorter than
    /// 1e-3 are rejected too, so that normalising them loses no precision).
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

    /// The published SplitMix64 reference values for seed 1234567 (Vigna's `splitmix64.c`),
    /// so a change to the generator cannot pass unnoticed.
    #[test]
    fn stream_matches_the_reference_implementation() {
        let mut r = SplitMix64::new(1_234_567);
        let got: Vec<u64> = (0..5).map(|_| r.next_u64()).collect();
        assert_eq!(
            got,
            [
                6_457_827_717_110_365_317,
                3_203_168_211_198_807_973,
                9_817_491_932_198_370_423,
                4_593_380_528_125_082_431,
                16_408_922_859_458_223_821,
            ]
        );
    }

    #[test]
    fn ranges_and_moments() {
        let mut r = SplitMix64::new(9);
        let n = 100_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n {
            let u = r.unit();
            assert!((0.0..1.0).contains(&u));
            let o = r.open_unit();
            assert!(o > 0.0 && o < 1.0);
            let x = r.uniform(-2.0, 3.0);
            assert!((-2.0..3.0).contains(&x));
            assert!(r.below(7) < 7);
            let g = r.gaussian();
            sum += g;
            sq += g * g;
        }
        let mean = sum / n as f64;
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((sq / n as f64 - 1.0).abs() < 0.02, "variance");
        assert!((r.unit_vector().norm() - 1.0).abs() < 1e-15);
        assert_eq!(
            r.clone().next_u64(),
            r.next_u64(),
            "a clone continues the stream"
        );
        assert_eq!(SplitMix64::new(0).below(0), 0);
    }
}
