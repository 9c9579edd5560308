//! The paper's forward model (eq 1, 2, 11, 12, 17, 18) as pure `f64` functions with analytic
//! derivatives, shared by the fit and the synthesiser. No I/O, no async, no allocation in the
//! per-observation kernels.
//!
//! # Conventions
//! - Units mm; the object frame is the world frame of the camera projection
//!   ([`crate::geometry::Camera`]); z up. Image u right, v down, pixel centres at integers.
//! - A pixel's surface point is `x = c + lambda ray` (eq 12), `lambda` the distance from the
//!   camera centre `c`, which is also eq 2's view point `v`.
//! - Lights are in the object frame after eq 17: `l' = Q(q) l_rig + t`; eq 18's `eta_h` scales
//!   every basis of an image taken with a bulb at height `h`.
//! - Basis model (eq 2 with eq 18): `M_m = eta_h (d_m cos beta + s_m exp(rho_m alpha^2) / cos
//!   gamma)`, prediction `i = sum_m w_m M_m`, residual `r = i - i_observed` (RGB). A basis may
//!   replace eq 2's `exp(rho alpha^2)` with a microfacet lobe of the same `rho` ([`lobe`]).
//! - Observations are selected once with [`usable`] (`cos beta > COS_BETA_MIN = 0.05`,
//!   `cos gamma > COS_GAMMA_MIN = 0.1`); inside the selection the model is smooth and unclamped.
//!   See [`mod@shading`] for the rule and for `alpha -> 0`, [`normal`] for the boundary rule and
//!   the orientation of normals.
//!
//! # Layers
//! (a) [`mod@shading`]: `(n, x, v, l) -> (cos beta, cos gamma, alpha^2)` and gradients;
//! (b) [`basis`]: one basis' response and its derivatives in `(d, s, rho)`, the shading and `eta`,
//! its specular lobe's shape from [`lobe`] (eq 2's Gaussian, or a microfacet lobe);
//! (c) [`normal`]: stencil, points on rays, the eq 11 normal and `dn/dlambda`;
//! (d) [`observation`]: [`predict`] and [`observation_jacobian`] (layout in its doc comment).
//! [`gradient_check`] makes a finite-difference check of any of them one line.

pub mod basis;
pub mod gradient_check;
pub mod lobe;
pub mod normal;
pub mod observation;
pub mod shading;

pub use basis::{basis_response, basis_value, Basis, BasisResponse};
pub use lobe::{lobe_factor, lobe_value, DiffuseLaw, Lobe, LobeFactor, LobeKind, DIELECTRIC_F0};
pub use normal::{
    ray_point, stencil_normal, stencil_rays, surface_point, Difference, PixelGeometry, Stencil,
    SurfacePoint, DOWN, LEFT, NEIGHBOUR_OFFSETS, OWN, RIGHT, UP,
};
pub use observation::{
    observation_jacobian, predict, BasisBlock, Light, ObservationJacobian, Prediction,
};
pub use shading::{
    shading, shading_jacobian, usable, Shading, ShadingJacobian, COS_BETA_MIN, COS_GAMMA_MIN,
};
