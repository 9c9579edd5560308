//! Normals integrated to distances along the camera's rays (the Poisson step of a start without
//! range data). Pure numerics over plain data.
//!
//! Unknown per pixel: `l = ln lambda`, the log of the distance along its unit ray `r` from the
//! camera centre (eq 12: `x = c + lambda r`). Between 4-neighbours `a`, `b` the chord
//! `x_b - x_a` is perpendicular to their mean normal `m = N[n_a + n_b]`:
//! `lambda_b (m . r_b) = lambda_a (m . r_a)`, so `l_b - l_a = ln((m . r_a) / (m . r_b))`
//! ([`edge_difference`]). This is exact for a plane and for a sphere (a chord of a sphere is
//! perpendicular to the sum of its end normals) and second order otherwise; it holds for any
//! projection, not only a pinhole on the optical axis, and needs no depth-versus-distance
//! conversion. The edges' differences are then reconciled in the least-squares sense,
//! `min sum_e (l_b - l_a - d_e)^2`, whose normal equations are the graph Laplacian of the
//! mask (a discrete Poisson equation), solved by Jacobi-preconditioned conjugate gradients
//! ([`integrate`]). Its null space is one constant per connected component (the scale of
//! `lambda`): CG from zero on the consistent singular system converges to the solution with
//! zero mean per component, and the caller fixes the scale.

/// One 4-neighbour edge: `l[b] - l[a]` should be `difference`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    /// First node.
    pub a: u32,
    /// Second node.
    pub b: u32,
    /// The wanted `l[b] - l[a]`.
    pub difference: f64,
}

/// The largest `|l_b - l_a|` an edge may ask for: 0.05 is a 5% change of distance between
/// neighbours (a 50 mm step across one ~0.8 mm pixel at 1 m, a slope of 89 degrees). A
/// normal at the silhouette turns the ratio of [`edge_difference`] towards 0/0; the cap keeps
/// one such edge from tearing the surface.
pub const MAX_DIFFERENCE: f64 = 0.05;

/// The wanted `ln lambda_b - ln lambda_a` between pixels with normals `na`, `nb` and unit rays
/// `ra`, `rb` (see the module docs); `None` when the mean normal does not face the camera at
/// both ends (`m . r < 0`), capped at [`MAX_DIFFERENCE`].
pub fn edge_difference(
    na: &nalgebra::Vector3<f64>,
    nb: &nalgebra::Vector3<f64>,
    ra: &nalgebra::Vector3<f64>,
    rb: &nalgebra::Vector3<f64>,
) -> Option<f64> {
    let m = (na + nb).try_normalize(1e-12)?;
    let (da, db) = (m.dot(ra), m.dot(rb));
    if !(da < 0.0 && db < 0.0) {
        return None;
    }
    Some((da / db).ln().clamp(-MAX_DIFFERENCE, MAX_DIFFERENCE))
}

/// How the solve ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Integration {
    /// CG iterations.
    pub iterations: usize,
    /// Final residual norm relative to the right-hand side's.
    pub relative_residual: f64,
}

/// Least-squares `l` over `nodes` unknowns from `edges` (see the module docs), by CG from
/// `start` (zeros if empty) until the residual is below `tolerance` relative to the
/// right-hand side or after `max_iterations`. A node without an edge keeps its start (the
/// caller knows it has no neighbour: see [`degrees`]).
pub fn integrate(
    nodes: usize,
    edges: &[Edge],
    start: &[f64],
    tolerance: f64,
    max_iterations: usize,
) -> (Vec<f64>, Integration) {
    let degree = degrees(nodes, edges);
    // Right-hand side: A^T d, A the signed incidence matrix (+1 at b, -1 at a).
    let mut rhs = vec![0.0; nodes];
    for e in edges {
        rhs[e.b as usize] += e.difference;
        rhs[e.a as usize] -= e.difference;
    }
    let laplacian = |x: &[f64], out: &mut [f64]| {
        for (o, (x, d)) in out.iter_mut().zip(x.iter().zip(&degree)) {
            *o = f64::from(*d) * x;
        }
        for e in edges {
            let (a, b) = (e.a as usize, e.b as usize);
            out[a] -= x[b];
            out[b] -= x[a];
        }
    };
    let precondition = |r: &[f64], z: &mut [f64]| {
        for (z, (r, d)) in z.iter_mut().zip(r.iter().zip(&degree)) {
            *z = if *d > 0 { r / f64::from(*d) } else { 0.0 };
        }
    };
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let b_norm = norm(&rhs);
    let mut x = if start.len() == nodes {
        start.to_vec()
    } else {
        vec![0.0; nodes]
    };
    let mut q = vec![0.0; nodes];
    laplacian(&x, &mut q);
    let mut r: Vec<f64> = rhs.iter().zip(&q).map(|(b, lx)| b - lx).collect();
    let mut relative = if b_norm > 0.0 { norm(&r) / b_norm } else { 0.0 };
    if relative <= tolerance {
        return (
            x,
            Integration {
                iterations: 0,
                relative_residual: relative,
            },
        );
    }
    let mut z = vec![0.0; nodes];
    precondition(&r, &mut z);
    let mut p = z.clone();
    let mut rz: f64 = r.iter().zip(&z).map(|(a, b)| a * b).sum();
    let mut iterations = 0;
    while iterations < max_iterations {
        laplacian(&p, &mut q);
        let pq: f64 = p.iter().zip(&q).map(|(a, b)| a * b).sum();
        if pq <= 0.0 {
            break;
        }
        let alpha = rz / pq;
        for i in 0..nodes {
            x[i] += alpha * p[i];
            r[i] -= alpha * q[i];
        }
        iterations += 1;
        relative = norm(&r) / b_norm;
        if relative <= tolerance {
            break;
        }
        precondition(&r, &mut z);
        let rz_next: f64 = r.iter().zip(&z).map(|(a, b)| a * b).sum();
        let beta = rz_next / rz;
        rz = rz_next;
        for i in 0..nodes {
            p[i] = z[i] + beta * p[i];
        }
    }
    (
        x,
        Integration {
            iterations,
            relative_residual: relative,
        },
    )
}

/// Edges per node.
pub fn degrees(nodes: usize, edges: &[Edge]) -> Vec<u32> {
    let mut degree = vec![0u32; nodes];
    for e in edges {
        degree[e.a as usize] += 1;
        degree[e.b as usize] += 1;
    }
    degree
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Camera;
    use nalgebra::Vector3;

    /// A 64 x 64 camera on +x, 600 mm from the origin, looking at it.
    fn camera() -> Camera {
        Camera::look_at(
            150.0,
            150.0,
            31.5,
            31.5,
            64,
            64,
            Vector3::new(600.0, 0.0, 0.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("camera")
    }

    /// Per pixel: the unit ray and, where `surface` hits, the distance and normal.
    type Hit = Option<(f64, Vector3<f64>)>;

    fn cast(cam: &Camera, surface: impl Fn(&Vector3<f64>, &Vector3<f64>) -> Hit) -> Vec<Hit> {
        let c = cam.centre();
        (0..64 * 64)
            .map(|k| surface(&c, &cam.ray(f64::from(k % 64), f64::from(k / 64))))
            .collect()
    }

    /// Integrate the exact normals of `hits`; the worst and median distance errors (mm) after
    /// the best scale, over the pixels whose 4 neighbours all hit (interior) and over all.
    fn integrate_hits(cam: &Camera, hits: &[Hit]) -> (f64, f64, f64) {
        let index: Vec<Option<u32>> = {
            let mut next = 0;
            hits.iter()
                .map(|h| {
                    h.map(|_| {
                        next += 1;
                        next - 1
                    })
                })
                .collect()
        };
        let ray = |k: usize| cam.ray((k % 64) as f64, (k / 64) as f64);
        let mut edges = Vec::new();
        for k in 0..64 * 64 {
            for kk in [k + 1, k + 64] {
                if kk >= 64 * 64 || (kk == k + 1 && k % 64 == 63) {
                    continue;
                }
                if let (Some((_, na)), Some((_, nb))) = (hits[k], hits[kk]) {
                    if let Some(d) = edge_difference(&na, &nb, &ray(k), &ray(kk)) {
                        edges.push(Edge {
                            a: index[k].expect("hit"),
                            b: index[kk].expect("hit"),
                            difference: d,
                        });
                    }
                }
            }
        }
        let nodes = hits.iter().flatten().count();
        let (l, stats) = integrate(nodes, &edges, &[], 1e-12, 5000);
        assert!(stats.relative_residual < 1e-10, "{stats:?}");
        // The best scale: mean of ln(truth) - l.
        let truth: Vec<f64> = hits.iter().flatten().map(|(d, _)| *d).collect();
        let shift = truth.iter().zip(&l).map(|(t, l)| t.ln() - l).sum::<f64>() / nodes as f64;
        let (mut worst_interior, mut worst, mut errors) = (0.0f64, 0.0f64, Vec::new());
        for k in 0..64 * 64 {
            let Some(i) = index[k] else { continue };
            let e = ((l[i as usize] + shift).exp() - truth[i as usize]).abs();
            let interior = [k.wrapping_sub(1), k + 1, k.wrapping_sub(64), k + 64]
                .iter()
                .all(|&kk| kk < 64 * 64 && index[kk].is_some());
            if interior {
                worst_interior = worst_interior.max(e);
            }
            worst = worst.max(e);
            errors.push(e);
        }
        errors.sort_by(f64::total_cmp);
        (worst_interior, worst, errors[errors.len() / 2])
    }

    fn sphere(radius: f64) -> impl Fn(&Vector3<f64>, &Vector3<f64>) -> Hit {
        move |c, r| {
            let b = c.dot(r);
            let disc = b * b - (c.norm_squared() - radius * radius);
            (disc > 0.0).then(|| {
                let l = -b - disc.sqrt();
                (l, (c + r * l) / radius)
            })
        }
    }

    #[test]
    fn a_spheres_normals_integrate_back_to_the_sphere() {
        let cam = camera();
        let hits = cast(&cam, sphere(100.0));
        let (interior, all, median) = integrate_hits(&cam, &hits);
        // The chord rule is exact on a sphere: what is left is the cap at the silhouette,
        // whose one-pixel ring slopes beyond 89 degrees.
        assert!(median < 1e-6, "median {median} mm");
        assert!(interior < 0.5, "worst interior {interior} mm");
        assert!(all < 2.0, "worst {all} mm");
    }

    #[test]
    fn a_tilted_plane_integrates_exactly_and_a_bumpy_surface_closely() {
        let cam = camera();
        let n = Vector3::new(2.0, 0.5, -0.7).normalize();
        // The plane n . x = 0 through the origin.
        let plane = cast(&cam, |c, r| {
            let l = -n.dot(c) / n.dot(r);
            Some((l, n))
        });
        let (interior, all, _) = integrate_hits(&cam, &plane);
        assert!(interior < 1e-6 && all < 1e-6, "{interior} {all}");
        // x = h(y, z) = 20 cos(y / 15) cos(z / 20): slopes up to ~60 degrees, curvature radii
        // down to ~11 mm on ~4 mm pixels: even that coarse, the rule's second-order error
        // (0.06 mm median, 0.4 worst) stays below a range finder's (~1 mm).
        let bumps = cast(&cam, |c, r| {
            let h = |y: f64, z: f64| 20.0 * (y / 15.0).cos() * (z / 20.0).cos();
            // Newton on f(l) = c.x + l r.x - h(c.y + l r.y, c.z + l r.z).
            let mut l = 600.0;
            for _ in 0..50 {
                let x = c + r * l;
                let (hy, hz) = (
                    -20.0 / 15.0 * (x.y / 15.0).sin() * (x.z / 20.0).cos(),
                    -20.0 / 20.0 * (x.y / 15.0).cos() * (x.z / 20.0).sin(),
                );
                let f = x.x - h(x.y, x.z);
                let df = r.x - hy * r.y - hz * r.z;
                l -= f / df;
            }
            let x = c + r * l;
            let (hy, hz) = (
                -20.0 / 15.0 * (x.y / 15.0).sin() * (x.z / 20.0).cos(),
                -20.0 / 20.0 * (x.y / 15.0).cos() * (x.z / 20.0).sin(),
            );
            Some((l, Vector3::new(1.0, -hy, -hz).normalize()))
        });
        let (interior, _, median) = integrate_hits(&cam, &bumps);
        assert!(median < 0.1 && interior < 0.6, "{median} {interior} mm");
    }

    #[test]
    fn a_nodes_without_edges_stay_zero_and_components_have_zero_mean() {
        let edges = [
            Edge {
                a: 0,
                b: 1,
                difference: 0.5,
            },
            Edge {
                a: 3,
                b: 4,
                difference: -0.25,
            },
        ];
        let (l, _) = integrate(5, &edges, &[], 1e-14, 100);
        assert!((l[1] - l[0] - 0.5).abs() < 1e-12 && (l[0] + l[1]).abs() < 1e-12);
        assert!((l[4] - l[3] + 0.25).abs() < 1e-12 && (l[3] + l[4]).abs() < 1e-12);
        assert_eq!(l[2], 0.0);
        assert_eq!(degrees(5, &edges), vec![1, 1, 0, 1, 1]);
        // Facing away: no edge.
        let r = Vector3::new(-1.0, 0.0, 0.0);
        assert!(edge_difference(&-r, &-r, &r, &r).is_some());
        assert!(edge_difference(&r, &r, &r, &r).is_none());
    }
}
