//! `btfrig render` and `btfrig export` on a real fit: a synthetic vase (`btfrig synth`, a
//! quarter of the small size so the debug build stays fast) fitted by `btfrig fit` with one
//! frame held out, shared by every test of this binary. Renders are checked against the
//! measured frames and the exports against the fit's own files and the scene's ground truth,
//! read back independently (the `gltf` crate, a PLY reader here, `image`); `fit --holdout` on the
//! same session against `render --frame`.

mod common;
mod export;
mod holdout;
mod render;
mod viewer;
