//! Which weights a target pixel takes. On the object itself, its own fitted weights; for
//! texture transfer, a rectangular patch of the fitted weights ([`Region`]) tiled across the
//! target image in image space, anchored so that the patch lands on itself (target pixel
//! `(u, v)` takes texel `((u - x0) mod w, (v - y0) mod h)`). A patch's texels without weights
//! (background, excluded pixels) are filled from their fitted neighbours, so a region that
//! touches the rim still tiles without holes; a region with no fitted pixel is refused.

use crate::fitted::WeightGrid;

/// Pixels `x0 <= u < x1`, `y0 <= v < y1` of the fit's image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl Region {
    /// Parse `x0,y0,x1,y1`.
    pub fn parse(text: &str) -> Result<Region, String> {
        let v: Vec<u32> = text
            .split(',')
            .map(|s| s.trim().parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("{text:?}: want four non-negative integers x0,y0,x1,y1"))?;
        let [x0, y0, x1, y1] = v[..] else {
            return Err(format!("{text:?}: want four integers x0,y0,x1,y1"));
        };
        Ok(Region { x0, y0, x1, y1 })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.x1.saturating_sub(self.x0)
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.y1.saturating_sub(self.y0)
    }

    /// Non-empty and inside a `width x height` image; why not otherwise.
    pub fn check(&self, width: u32, height: u32) -> Result<(), String> {
        if self.x1 <= self.x0 || self.y1 <= self.y0 {
            return Err(format!(
                "{},{},{},{} is empty (want x0 < x1 and y0 < y1)",
                self.x0, self.y0, self.x1, self.y1
            ));
        }
        if self.x1 > width || self.y1 > height {
            return Err(format!(
                "{},{},{},{} exceeds the fit's {width}x{height} image",
                self.x0, self.y0, self.x1, self.y1
            ));
        }
        Ok(())
    }

    /// The largest square centred on the fitted pixels' centroid (at the fitted pixel nearest
    /// to it) whose every pixel has weights: the default patch for a transfer. `None` when the
    /// grid has no fitted pixel.
    pub fn default_for(grid: &WeightGrid) -> Option<Region> {
        let (mut su, mut sv, mut count) = (0.0, 0.0, 0usize);
        for v in 0..grid.height {
            for u in 0..grid.width {
                if grid.has(u, v) {
                    su += f64::from(u);
                    sv += f64::from(v);
                    count += 1;
                }
            }
        }
        if count == 0 {
            return None;
        }
        let (cu, cv) = (su / count as f64, sv / count as f64);
        let mut best = (f64::INFINITY, 0, 0);
        for v in 0..grid.height {
            for u in 0..grid.width {
                let d = (f64::from(u) - cu).powi(2) + (f64::from(v) - cv).powi(2);
                if grid.has(u, v) && d < best.0 {
                    best = (d, u, v);
                }
            }
        }
        let (_, u, v) = best;
        let all = |r: u32| {
            (v.saturating_sub(r)..=v + r)
                .all(|y| (u.saturating_sub(r)..=u + r).all(|x| grid.has(x, y)))
                && u >= r
                && v >= r
        };
        let mut r = 0;
        while all(r + 1) {
            r += 1;
        }
        Some(Region {
            x0: u - r,
            y0: v - r,
            x1: u + r + 1,
            y1: v + r + 1,
        })
    }
}

/// A region's weights, holes filled, ready to tile.
#[derive(Debug, Clone, PartialEq)]
pub struct Patch {
    /// Where it was cut.
    pub region: Region,
    /// Bases per texel.
    pub n: usize,
    /// Row-major `height x width x n`.
    pub data: Vec<f64>,
    /// Texels that had no weights and were filled.
    pub filled: usize,
}

impl Patch {
    /// Cut `region` out of `grid` and fill its holes (see the module docs).
    pub fn cut(grid: &WeightGrid, region: Region) -> Result<Patch, String> {
        region.check(grid.width, grid.height)?;
        let (w, h, n) = (region.width() as usize, region.height() as usize, grid.n);
        let mut data = vec![0.0; w * h * n];
        let mut known = vec![false; w * h];
        for j in 0..h {
            for i in 0..w {
                if let Some(ws) = grid.at(region.x0 + i as u32, region.y0 + j as u32) {
                    let k = j * w + i;
                    known[k] = true;
                    for (d, s) in data[k * n..(k + 1) * n].iter_mut().zip(ws) {
                        *d = f64::from(*s);
                    }
                }
            }
        }
        let holes = known.iter().filter(|k| !**k).count();
        if holes == w * h {
            return Err(format!(
                "{},{},{},{} holds no fitted pixel",
                region.x0, region.y0, region.x1, region.y1
            ));
        }
        // Grow the known texels one ring at a time: each hole next to known texels takes
        // their mean.
        while known.iter().any(|k| !k) {
            let before = known.clone();
            for j in 0..h {
                for i in 0..w {
                    let k = j * w + i;
                    if before[k] {
                        continue;
                    }
                    let mut sum = vec![0.0; n];
                    let mut count = 0.0;
                    let neighbours = [
                        (i.wrapping_sub(1), j),
                        (i + 1, j),
                        (i, j.wrapping_sub(1)),
                        (i, j + 1),
                    ];
                    for (a, b) in neighbours {
                        if a < w && b < h && before[b * w + a] {
                            let kk = b * w + a;
                            for (s, d) in sum.iter_mut().zip(&data[kk * n..(kk + 1) * n]) {
                                *s += d;
                            }
                            count += 1.0;
                        }
                    }
                    if count > 0.0 {
                        for (d, s) in data[k * n..(k + 1) * n].iter_mut().zip(&sum) {
                            *d = s / count;
                        }
                        known[k] = true;
                    }
                }
            }
        }
        Ok(Patch {
            region,
            n,
            data,
            filled: holes,
        })
    }

    /// The weights of the texel target pixel `(u, v)` takes.
    pub fn tile(&self, u: u32, v: u32) -> &[f64] {
        let (w, h) = (self.region.width() as i64, self.region.height() as i64);
        let i = (i64::from(u) - i64::from(self.region.x0)).rem_euclid(w) as usize;
        let j = (i64::from(v) - i64::from(self.region.y0)).rem_euclid(h) as usize;
        let k = j * w as usize + i;
        &self.data[k * self.n..(k + 1) * self.n]
    }
}

/// The weights of a target image.
#[derive(Debug, Clone, Copy)]
pub enum Texture<'a> {
    /// Each pixel its own fitted weights (the object itself).
    Own(&'a WeightGrid),
    /// A patch tiled across the image (texture transfer).
    Tiled(&'a Patch),
}

impl Texture<'_> {
    /// Weights per texel.
    pub fn bases(&self) -> usize {
        match self {
            Texture::Own(grid) => grid.n,
            Texture::Tiled(patch) => patch.n,
        }
    }

    /// Write pixel `(u, v)`'s weights into `out` (length `n`); `false` where it has none.
    pub fn weights(&self, u: u32, v: u32, out: &mut [f64]) -> bool {
        match self {
            Texture::Own(grid) => match grid.at(u, v) {
                Some(w) => {
                    for (o, x) in out.iter_mut().zip(w) {
                        *o = f64::from(*x);
                    }
                    true
                }
                None => false,
            },
            Texture::Tiled(patch) => {
                out.copy_from_slice(patch.tile(u, v));
                true
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6x5 grid with 2 bases: texel (u, v) has weights (u, v) inside a 4x3 block at (1, 1).
    fn grid() -> WeightGrid {
        let (w, h) = (6u32, 5u32);
        let mut data = vec![f32::NAN; (w * h * 2) as usize];
        for v in 1..4 {
            for u in 1..5 {
                let k = ((v * w + u) * 2) as usize;
                data[k] = u as f32;
                data[k + 1] = v as f32;
            }
        }
        WeightGrid {
            width: w,
            height: h,
            n: 2,
            data,
        }
    }

    #[test]
    fn a_patch_tiles_onto_itself_and_repeats_with_its_size() {
        let g = grid();
        let p = Patch::cut(&g, Region::parse("1,1,5,4").expect("region")).expect("patch");
        assert_eq!(p.filled, 0);
        for v in 1..4 {
            for u in 1..5 {
                assert_eq!(p.tile(u, v), &[f64::from(u), f64::from(v)]);
                assert_eq!(p.tile(u + 4, v + 3), p.tile(u, v));
                assert_eq!(p.tile(u + 40, v + 30), p.tile(u, v));
            }
        }
        // Left of and above the region wraps round to its far side.
        assert_eq!(p.tile(0, 0), &[4.0, 3.0]);
    }

    #[test]
    fn holes_are_filled_from_fitted_neighbours_and_empty_regions_refused() {
        let g = grid();
        let p = Patch::cut(&g, Region::parse("0,0,3,3").expect("region")).expect("patch");
        assert_eq!(p.filled, 5); // row 0 and column 0
        assert_eq!(p.tile(0, 1), &[1.0, 1.0]); // from (1, 1)
        assert_eq!(p.tile(1, 0), &[1.0, 1.0]);
        assert_eq!(p.tile(2, 0), &[2.0, 1.0]);
        assert_eq!(p.tile(0, 0), &[1.0, 1.0]); // second ring: mean of two filled neighbours
        let err = Patch::cut(&g, Region::parse("5,0,6,5").expect("region")).unwrap_err();
        assert!(err.contains("no fitted pixel"), "{err}");
        assert!(Patch::cut(&g, Region::parse("2,2,2,4").expect("r")).is_err());
        assert!(Patch::cut(&g, Region::parse("0,0,7,2").expect("r"))
            .unwrap_err()
            .contains("6x5"));
        assert!(Region::parse("1,2,3").is_err());
        assert!(Region::parse("1,2,3,-4").is_err());
    }

    #[test]
    fn the_default_region_is_the_largest_fitted_square_at_the_centroid() {
        let r = Region::default_for(&grid()).expect("region");
        // Centroid (2.5, 2); the nearest fitted pixel is (2, 2), whose 3x3 square is fitted.
        assert_eq!(
            r,
            Region {
                x0: 1,
                y0: 1,
                x1: 4,
                y1: 4
            }
        );
        let empty = WeightGrid {
            width: 2,
            height: 2,
            n: 1,
            data: vec![f32::NAN; 4],
        };
        assert_eq!(Region::default_for(&empty), None);
    }
}
