//! Host-side motion timing from the `HELLO` capabilities (trapezoidal velocity profile).

use crate::message::Capabilities;
use crate::number::Millideg;

/// Integer square root (floor) of a `u128`.
fn isqrt(n: u128) -> u128 {
    if n < 2 {
        return n;
    }
    // Newton's method from an overestimate; converges monotonically downward.
    let mut x = n;
    let mut y = n / 2 + n % 2;
    while y < x {
        x = y;
        y = (x + n / x) / 2;
    }
    x
}

impl Capabilities {
    /// Nominal time in ms (rounded up) to travel `distance` millidegrees from rest to rest:
    /// accelerate at `accel` to `speed`, cruise, decelerate. If the move is too short to reach
    /// `speed` (distance < speed²/accel) the profile is a triangle: `2·sqrt(d/a)`; otherwise
    /// `d/v + v/a`. Returns `u32::MAX` when `speed` or `accel` is 0.
    pub fn motion_time_ms(&self, distance: u32) -> u32 {
        let (d, v, a) = (
            u128::from(distance),
            u128::from(self.speed),
            u128::from(self.accel),
        );
        if v == 0 || a == 0 {
            return u32::MAX;
        }
        let ms = if d * a >= v * v {
            // 1000·d/v + 1000·v/a, each rounded up.
            (1000 * d).div_ceil(v) + (1000 * v).div_ceil(a)
        } else {
            // 2·1000·sqrt(d/a) = 2·sqrt(10^6·d/a), rounded up.
            let q = (1_000_000 * d).div_ceil(a);
            let r = isqrt(q);
            2 * if r * r < q { r + 1 } else { r }
        };
        u32::try_from(ms).unwrap_or(u32::MAX)
    }

    /// How long the host waits for `DONE MOVE` after `OK MOVE`: twice the nominal time plus 1 s.
    pub fn move_timeout_ms(&self, from: Millideg, to: Millideg) -> u32 {
        let distance = (i64::from(to.0) - i64::from(from.0)).unsigned_abs();
        let distance = u32::try_from(distance).unwrap_or(u32::MAX);
        self.motion_time_ms(distance)
            .saturating_mul(2)
            .saturating_add(1000)
    }

    /// How long the host waits for `DONE HOME`: as a move over the whole travel `min..max`.
    pub fn home_timeout_ms(&self) -> u32 {
        self.move_timeout_ms(self.min, self.max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::FwText;

    fn caps(speed: u32, accel: u32) -> Capabilities {
        Capabilities {
            firmware: FwText::from_str("t").unwrap(),
            version: FwText::from_str("1").unwrap(),
            proto: 1,
            heights: 6,
            lamps: 6,
            res_mdeg: 10,
            min: Millideg(-180_000),
            max: Millideg(180_000),
            speed,
            accel,
            settle_ms: 200,
            warmup_ms: 300,
        }
    }

    #[test]
    fn trapezoid_and_triangle() {
        // 30 deg/s, 60 deg/s²: ramps cover 15 deg in total.
        let c = caps(30_000, 60_000);
        // 90 deg: 90/30 + 30/60 = 3.5 s.
        assert_eq!(c.motion_time_ms(90_000), 3500);
        // Exactly the ramp distance: both formulas give 1 s.
        assert_eq!(c.motion_time_ms(15_000), 1000);
        // 3.75 deg: triangle, 2*sqrt(3.75/60) = 0.5 s.
        assert_eq!(c.motion_time_ms(3_750), 500);
        assert_eq!(c.motion_time_ms(0), 0);
        // Timeout: 2 x 3.5 s + 1 s.
        assert_eq!(c.move_timeout_ms(Millideg(0), Millideg(-90_000)), 8000);
        // Home: 360 deg -> 12.5 s nominal -> 26 s.
        assert_eq!(c.home_timeout_ms(), 26_000);
        assert_eq!(caps(0, 1).motion_time_ms(1), u32::MAX);
    }

    #[test]
    fn isqrt_exact() {
        for n in 0..2000u128 {
            let r = isqrt(n);
            assert!(r * r <= n && (r + 1) * (r + 1) > n, "{n}");
        }
        assert_eq!(
            isqrt(u128::from(u64::MAX) * u128::from(u64::MAX)),
            u128::from(u64::MAX)
        );
    }
}
