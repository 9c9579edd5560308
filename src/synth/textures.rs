//! Procedural solid textures of the synthetic scenes, evaluated at surface points (object
//! frame): albedo patches with sharp edges (3-D Voronoi cells, each one of a few glaze colours),
//! a smooth specular weight field in `[0.3, 1.0]`, and for two-glaze scenes a sharp partition into
//! two glaze regions. Seeded; pure functions of the point.

use nalgebra::Vector3;

use super::noise::{domain, key, Stream};

/// Glaze colours (linear RGB albedo, every channel in 0.1..0.8: the diffuse term stays below
/// 0.8 * eta_max of full scale, so diffuse pixels never saturate).
pub const PALETTE: [[f64; 3]; 5] = [
    [0.70, 0.45, 0.25], // warm brown
    [0.25, 0.35, 0.62], // blue
    [0.76, 0.72, 0.60], // cream
    [0.45, 0.16, 0.12], // dark red (hidasuki)
    [0.18, 0.46, 0.30], // green
];

/// Number of Voronoi sites in the object's bounding cube (cells ~40 mm across).
const CELLS: usize = 120;

/// Range of the specular weight field.
pub const SPECULAR_WEIGHT_RANGE: [f64; 2] = [0.3, 1.0];

/// One plane wave `sin(k . x + phase)`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Wave {
    k: Vector3<f64>,
    phase: f64,
}

impl Wave {
    fn random(s: &mut Stream, wavelength_mm: f64) -> Wave {
        Wave {
            k: s.unit_vector() * (std::f64::consts::TAU / wavelength_mm),
            phase: s.uniform(0.0, std::f64::consts::TAU),
        }
    }

    fn at(&self, x: &Vector3<f64>) -> f64 {
        (self.k.dot(x) + self.phase).sin()
    }
}

/// The textures of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Textures {
    /// Voronoi sites with their albedo.
    cells: Vec<(Vector3<f64>, Vector3<f64>)>,
    /// Three waves averaged into the specular weight.
    specular: [Wave; 3],
    /// Two waves whose sum thresholds the glaze regions (two-glaze scenes only).
    glaze: Option<[Wave; 2]>,
}

impl Textures {
    /// The textures for `seed`; `two_glaze` adds the glaze partition.
    pub fn new(seed: u64, two_glaze: bool) -> Textures {
        let mut s = Stream::new(key(&[seed, domain::TEXTURE]));
        let cells = (0..CELLS)
            .map(|_| {
                let site = Vector3::new(
                    s.uniform(-110.0, 110.0),
                    s.uniform(-110.0, 110.0),
                    s.uniform(-110.0, 110.0),
                );
                let colour = PALETTE[(s.next_u64() % PALETTE.len() as u64) as usize];
                (site, Vector3::from(colour))
            })
            .collect();
        let specular = [0; 3].map(|_| {
            let wavelength = s.uniform(90.0, 160.0);
            Wave::random(&mut s, wavelength)
        });
        let glaze = two_glaze.then(|| [Wave::random(&mut s, 150.0), Wave::random(&mut s, 90.0)]);
        Textures {
            cells,
            specular,
            glaze,
        }
    }

    /// RGB albedo at `x`: the colour of the nearest Voronoi site (sharp cell edges).
    pub fn albedo(&self, x: &Vector3<f64>) -> Vector3<f64> {
        let mut best = (f64::INFINITY, Vector3::zeros());
        for (site, colour) in &self.cells {
            let d = (site - x).norm_squared();
            if d < best.0 {
                best = (d, *colour);
            }
        }
        best.1
    }

    /// The specular weight at `x`, smooth, in [`SPECULAR_WEIGHT_RANGE`].
    pub fn specular_weight(&self, x: &Vector3<f64>) -> f64 {
        let [lo, hi] = SPECULAR_WEIGHT_RANGE;
        let mean = self.specular.iter().map(|w| w.at(x)).sum::<f64>() / 3.0;
        lo + (hi - lo) * 0.5 * (mean + 1.0)
    }

    /// Which glaze `x` belongs to: 0, or 1 inside the second glaze's region.
    pub fn glaze(&self, x: &Vector3<f64>) -> usize {
        match &self.glaze {
            Some([a, b]) => usize::from(a.at(x) + 0.6 * b.at(x) > 0.25),
            None => 0,
        }
    }

    /// Number of glazes (specular bases).
    pub fn glazes(&self) -> usize {
        if self.glaze.is_some() {
            2
        } else {
            1
        }
    }

    /// The true weights at `x` in basis order: R, G, B albedo, then one specular weight per
    /// glaze (zero for the glazes `x` does not belong to).
    pub fn weights(&self, x: &Vector3<f64>) -> Vec<f64> {
        let a = self.albedo(x);
        let mut w = vec![a.x, a.y, a.z];
        let g = self.glaze(x);
        let ws = self.specular_weight(x);
        w.extend((0..self.glazes()).map(|k| if k == g { ws } else { 0.0 }));
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_edges_and_glazes() {
        let t = Textures::new(3, true);
        let mut s = Stream::new(77);
        let mut glaze_counts = [0usize; 2];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut colours = std::collections::BTreeSet::new();
        for _ in 0..20_000 {
            let x = s.unit_vector() * 90.0;
            let w = t.weights(&x);
            assert_eq!(w.len(), 5);
            assert!(w[..3].iter().all(|v| (0.1..=0.8).contains(v)), "{w:?}");
            let ws = t.specular_weight(&x);
            assert!((0.3..=1.0).contains(&ws));
            lo = lo.min(ws);
            hi = hi.max(ws);
            let g = t.glaze(&x);
            glaze_counts[g] += 1;
            assert_eq!(w[3 + g], ws);
            assert_eq!(w[3 + 1 - g], 0.0);
            colours.insert(format!("{:?}", t.albedo(&x)));
        }
        // The field uses most of its range; both glazes and several colours appear.
        assert!(lo < 0.45 && hi > 0.85, "{lo} {hi}");
        assert!(glaze_counts.iter().all(|&c| c > 2000), "{glaze_counts:?}");
        assert!(colours.len() >= 4, "{colours:?}");
        // Albedo edges are sharp: along a line the colour changes in single jumps.
        let mut jumps = 0;
        let mut prev = t.albedo(&Vector3::new(-90.0, 0.0, 0.0));
        for i in 1..=18_000 {
            let a = t.albedo(&Vector3::new(-90.0 + 0.01 * f64::from(i), 0.0, 0.0));
            if a != prev {
                jumps += 1;
            }
            prev = a;
        }
        assert!(jumps >= 2, "{jumps}");
        assert_eq!(Textures::new(3, false).glazes(), 1);
        assert_ne!(Textures::new(3, false), Textures::new(4, false));
    }
}
