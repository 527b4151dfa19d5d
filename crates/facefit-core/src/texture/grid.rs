//! Operations on texel grids for texture fusion: the chamfer distance transform behind
//! the feather, push-pull filling, the 5-tap Gaussian/Laplacian pyramid of the multiband
//! blend (Burt & Adelson 1983) and gutter dilation.
//!
//! Grids are row-major, row 0 at the top. Rows clamp at the top and bottom edge; columns
//! clamp too, or wrap around for the cylindrical atlas (whose u is periodic).

use std::f32::consts::SQRT_2;

use rayon::prelude::*;

/// The shape of a texel grid and how its columns are addressed past the edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Grid {
    pub width: usize,
    pub height: usize,
    /// Columns wrap around (x = −1 is the last column) instead of clamping.
    pub wrap_x: bool,
}

impl Grid {
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Column `x` after clamping or wrapping.
    fn col(&self, x: isize) -> usize {
        let w = self.width as isize;
        if self.wrap_x {
            x.rem_euclid(w) as usize
        } else {
            x.clamp(0, w - 1) as usize
        }
    }

    /// Row `y` after clamping.
    fn row(&self, y: isize) -> usize {
        y.clamp(0, self.height as isize - 1) as usize
    }

    /// The column left of `x`, if any.
    fn left(&self, x: usize) -> Option<usize> {
        if x > 0 {
            Some(x - 1)
        } else if self.wrap_x && self.width > 1 {
            Some(self.width - 1)
        } else {
            None
        }
    }

    /// The column right of `x`, if any.
    fn right(&self, x: usize) -> Option<usize> {
        if x + 1 < self.width {
            Some(x + 1)
        } else if self.wrap_x && self.width > 1 {
            Some(0)
        } else {
            None
        }
    }

    /// The next coarser pyramid level: half the size, rounded up, at least 1×1.
    pub fn half(&self) -> Grid {
        Grid {
            width: self.width.div_ceil(2).max(1),
            height: self.height.div_ceil(2).max(1),
            wrap_x: self.wrap_x,
        }
    }

    /// The up to 8 neighbours of texel `i`, in a fixed order (row above, own row, row
    /// below; left to right).
    fn neighbours(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        let (x, y) = (i % self.width, i / self.width);
        let rows = [
            y.checked_sub(1),
            Some(y),
            (y + 1 < self.height).then_some(y + 1),
        ];
        let cols = [self.left(x), Some(x), self.right(x)];
        rows.into_iter().flatten().flat_map(move |r| {
            cols.into_iter()
                .flatten()
                .filter(move |&c| !(r == y && c == x))
                .map(move |c| r * self.width + c)
        })
    }
}

/// Chamfer distance (steps 1 and √2) in texels from every texel to the nearest
/// `source` texel; infinite where there is none. Two raster passes (forward, backward);
/// with wrapped columns the pair runs twice so distances propagate across the wrap.
///
/// Each row of a pass is done in two steps: first the terms from the previous row (final
/// for this pass, so this step vectorises), then the sequential scan along the row. The
/// minimum does not depend on the order of its terms, so this gives exactly the values
/// of the texel-by-texel raster scan.
pub(super) fn chamfer_distance(grid: Grid, source: &[bool]) -> Vec<f32> {
    let (w, h) = (grid.width, grid.height);
    let mut d: Vec<f32> = source
        .iter()
        .map(|&s| if s { 0.0 } else { f32::INFINITY })
        .collect();
    if w == 0 || h == 0 {
        return d;
    }
    let wrap = grid.wrap_x && w > 1;
    let rounds = if grid.wrap_x { 2 } else { 1 };
    for _ in 0..rounds {
        // Forward: left, up-left, up, up-right.
        for y in 0..h {
            let (before, rest) = d.split_at_mut(y * w);
            let row = &mut rest[..w];
            // The texel left of column 0 (wrapping) is read before this row changes.
            let wrap_left = row[w - 1];
            if y > 0 {
                let up = &before[(y - 1) * w..];
                vertical_terms(row, up, wrap);
            }
            if wrap {
                row[0] = row[0].min(wrap_left + 1.0);
            }
            for x in 1..w {
                row[x] = row[x].min(row[x - 1] + 1.0);
            }
        }
        // Backward: right, down-right, down, down-left.
        for y in (0..h).rev() {
            let (head, after) = d.split_at_mut((y + 1) * w);
            let row = &mut head[y * w..];
            let wrap_right = row[0];
            if y + 1 < h {
                let down = &after[..w];
                vertical_terms(row, down, wrap);
            }
            if wrap {
                row[w - 1] = row[w - 1].min(wrap_right + 1.0);
            }
            for x in (0..w - 1).rev() {
                row[x] = row[x].min(row[x + 1] + 1.0);
            }
        }
    }
    d
}

/// `row[x] = min(row[x], other[x] + 1, other[x ± 1] + √2)`, the neighbours of column
/// `x` in the adjacent row `other` (wrapping or clamped away at the ends).
fn vertical_terms(row: &mut [f32], other: &[f32], wrap: bool) {
    let w = row.len();
    let other = &other[..w];
    row[0] = row[0].min(other[0] + 1.0);
    if w > 1 {
        row[0] = row[0].min(other[1] + SQRT_2);
        if wrap {
            row[0] = row[0].min(other[w - 1] + SQRT_2);
        }
        for x in 1..w - 1 {
            let v = row[x]
                .min(other[x] + 1.0)
                .min(other[x - 1] + SQRT_2)
                .min(other[x + 1] + SQRT_2);
            row[x] = v;
        }
        let l = w - 1;
        row[l] = row[l].min(other[l] + 1.0).min(other[l - 1] + SQRT_2);
        if wrap {
            row[l] = row[l].min(other[0] + SQRT_2);
        }
    }
}

/// Bilinear lookup at continuous texel coordinates (texel centres at integers).
fn bilinear<const C: usize>(grid: Grid, data: &[[f32; C]], fx: f64, fy: f64) -> [f32; C] {
    let (x0, y0) = (fx.floor(), fy.floor());
    let (tx, ty) = ((fx - x0) as f32, (fy - y0) as f32);
    let (x0, y0) = (x0 as isize, y0 as isize);
    let (xa, xb) = (grid.col(x0), grid.col(x0 + 1));
    let (ya, yb) = (grid.row(y0), grid.row(y0 + 1));
    let w = grid.width;
    let (a, b, c, d) = (
        data[ya * w + xa],
        data[ya * w + xb],
        data[yb * w + xa],
        data[yb * w + xb],
    );
    std::array::from_fn(|k| {
        let top = a[k] + (b[k] - a[k]) * tx;
        let bottom = c[k] + (d[k] - c[k]) * tx;
        top + (bottom - top) * ty
    })
}

/// Fills the texels that are not `known` by push-pull: each coarser level averages the
/// known texels among its 2×2 children (a texel with any known child is known), down to
/// 1×1; then, from the coarsest level up, every unknown texel takes the bilinear
/// interpolation of the (already filled) level below it in resolution. Known texels keep
/// their values; with no known texel at all everything becomes black.
///
/// Extra memory: the coarser levels, a third of the grid's colours and flags.
pub(super) fn push_pull(grid: Grid, colour: &mut [[f32; 3]], known: &[bool]) {
    // The coarser levels, finest first.
    let mut levels: Vec<(Grid, Vec<[f32; 3]>, Vec<bool>)> = Vec::new();
    loop {
        let (g, c, k): (Grid, &[[f32; 3]], &[bool]) = match levels.last() {
            Some((g, c, k)) => (*g, c, k),
            None => (grid, colour, known),
        };
        if g.width == 1 && g.height == 1 {
            break;
        }
        let next = push(g, c, k);
        levels.push(next);
    }
    // Pull: fill each level from the next coarser one, coarsest first.
    for l in (0..levels.len().saturating_sub(1)).rev() {
        let (upper, lower) = levels.split_at_mut(l + 1);
        let (g, c, k) = &mut upper[l];
        let (coarse_grid, coarse, _) = &lower[0];
        fill_from(*g, c, k, *coarse_grid, coarse);
    }
    if let Some((g, c, _)) = levels.first() {
        fill_from(grid, colour, known, *g, c);
    }
}

/// One push step: the mean of the known texels among each texel's 2×2 children.
fn push(grid: Grid, colour: &[[f32; 3]], known: &[bool]) -> (Grid, Vec<[f32; 3]>, Vec<bool>) {
    let half = grid.half();
    let mut c = vec![[0.0f32; 3]; half.len()];
    let mut k = vec![false; half.len()];
    c.par_chunks_mut(half.width)
        .zip(k.par_chunks_mut(half.width))
        .enumerate()
        .for_each(|(y, (c_row, k_row))| {
            for x in 0..half.width {
                let mut sum = [0.0f32; 3];
                let mut n = 0u32;
                for fy in 2 * y..(2 * y + 2).min(grid.height) {
                    for fx in 2 * x..(2 * x + 2).min(grid.width) {
                        let i = fy * grid.width + fx;
                        if known[i] {
                            let v = colour[i];
                            sum = [sum[0] + v[0], sum[1] + v[1], sum[2] + v[2]];
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    let s = 1.0 / n as f32;
                    c_row[x] = [sum[0] * s, sum[1] * s, sum[2] * s];
                    k_row[x] = true;
                }
            }
        });
    (half, c, k)
}

/// Sets every texel of `fine` that is not `known` to the bilinear interpolation of
/// `coarse` at its centre.
fn fill_from(
    grid: Grid,
    fine: &mut [[f32; 3]],
    known: &[bool],
    coarse_grid: Grid,
    coarse: &[[f32; 3]],
) {
    let sx = coarse_grid.width as f64 / grid.width as f64;
    let sy = coarse_grid.height as f64 / grid.height as f64;
    fine.par_chunks_mut(grid.width)
        .zip(known.par_chunks(grid.width))
        .enumerate()
        .for_each(|(y, (row, known))| {
            let fy = (y as f64 + 0.5) * sy - 0.5;
            for x in 0..grid.width {
                if !known[x] {
                    let fx = (x as f64 + 0.5) * sx - 0.5;
                    row[x] = bilinear(coarse_grid, coarse, fx, fy);
                }
            }
        });
}

/// The binomial filter `[1 4 6 4 1] / 16` of the Burt–Adelson pyramid.
const KERNEL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// One Gaussian pyramid step: blur with [`KERNEL`] and keep every second texel (coarse
/// texel `i` sits on fine texel `2i`). Rows run in parallel; every value is computed
/// exactly as by a sequential pass.
pub(super) fn reduce<const C: usize>(grid: Grid, src: &[[f32; C]]) -> (Grid, Vec<[f32; C]>) {
    let half = grid.half();
    let (w, hw) = (grid.width, half.width);
    let mut rows = vec![[0.0f32; C]; hw * grid.height];
    rows.par_chunks_mut(hw).enumerate().for_each(|(y, out)| {
        let line = &src[y * w..(y + 1) * w];
        for (x, o) in out.iter_mut().enumerate() {
            let mut acc = [0.0f32; C];
            for (m, k) in KERNEL.iter().enumerate() {
                let s = line[grid.col(2 * x as isize + m as isize - 2)];
                for c in 0..C {
                    acc[c] += k * s[c];
                }
            }
            *o = acc;
        }
    });
    let mut out = vec![[0.0f32; C]; half.len()];
    out.par_chunks_mut(hw).enumerate().for_each(|(y, out)| {
        let taps: [&[[f32; C]]; 5] = std::array::from_fn(|m| {
            let r = grid.row(2 * y as isize + m as isize - 2);
            &rows[r * hw..(r + 1) * hw]
        });
        for (x, o) in out.iter_mut().enumerate() {
            let mut acc = [0.0f32; C];
            for (m, k) in KERNEL.iter().enumerate() {
                let s = taps[m][x];
                for c in 0..C {
                    acc[c] += k * s[c];
                }
            }
            *o = acc;
        }
    });
    (half, out)
}

/// The taps of the expand filter for fine index `i`: fine `2j` takes coarse `j − 1, j,
/// j + 1` with `1/8, 6/8, 1/8`; fine `2j + 1` takes `j, j + 1` with `1/2, 1/2`.
fn expand_taps(i: usize) -> [(isize, f32); 3] {
    let j = (i / 2) as isize;
    if i.is_multiple_of(2) {
        [(j - 1, 0.125), (j, 0.75), (j + 1, 0.125)]
    } else {
        [(j, 0.5), (j + 1, 0.5), (j, 0.0)]
    }
}

/// The Burt–Adelson expand: upsample `src` (on `coarse`, the [`Grid::half`] of `fine`)
/// to `fine` with [`KERNEL`] interpolation; the inverse step of [`reduce`]. Each
/// upsampled row goes to `sink(y, row)` (rows in parallel, each with its own scratch
/// row), so callers that only combine it with another level need no full-resolution
/// buffer of it.
pub(super) fn expand_rows<const C: usize, T: Send>(
    coarse: Grid,
    src: &[[f32; C]],
    fine: Grid,
    rows_out: impl IndexedParallelIterator<Item = T>,
    sink: impl Fn(usize, &[[f32; C]], T) + Sync + Send,
) {
    let (cw, fw) = (coarse.width, fine.width);
    let mut rows = vec![[0.0f32; C]; fw * coarse.height];
    rows.par_chunks_mut(fw).enumerate().for_each(|(y, out)| {
        let line = &src[y * cw..(y + 1) * cw];
        for (x, o) in out.iter_mut().enumerate() {
            let mut acc = [0.0f32; C];
            for (j, k) in expand_taps(x) {
                let s = line[coarse.col(j)];
                for c in 0..C {
                    acc[c] += k * s[c];
                }
            }
            *o = acc;
        }
    });
    rows_out.enumerate().for_each_init(
        || vec![[0.0f32; C]; fw],
        |buf, (y, item)| {
            let taps = expand_taps(y).map(|(j, k)| {
                let r = coarse.row(j);
                (&rows[r * fw..(r + 1) * fw], k)
            });
            for (x, o) in buf.iter_mut().enumerate() {
                let mut acc = [0.0f32; C];
                for &(r, k) in &taps {
                    let s = r[x];
                    for c in 0..C {
                        acc[c] += k * s[c];
                    }
                }
                *o = acc;
            }
            sink(y, buf, item);
        },
    );
}

/// The multiband blend in progress: per level, the weighted sum of the views' Laplacian
/// bands and the sum of their weights (Gaussian pyramids of the normalised weight maps),
/// accumulated one view at a time so only one view's pyramid exists at once.
pub(super) struct BlendPyramid {
    levels: Vec<BlendLevel>,
}

/// One level of a [`BlendPyramid`]: its grid, weighted band sum and weight sum.
type BlendLevel = (Grid, Vec<[f32; 3]>, Vec<[f32; 1]>);

impl BlendPyramid {
    /// An empty blend of `bands` levels (≥ 1; level `bands − 1` is the low-pass residual).
    pub fn new(grid: Grid, bands: u32) -> BlendPyramid {
        let mut levels = Vec::new();
        let mut g = grid;
        for _ in 0..bands.max(1) {
            levels.push((g, vec![[0.0; 3]; g.len()], vec![[0.0]; g.len()]));
            g = g.half();
        }
        BlendPyramid { levels }
    }

    /// Adds one view: its colour (filled everywhere) and normalised weight map.
    /// Transient memory beyond the two inputs: about 10 bytes per texel of the finest
    /// level (the next level and the expand filter's half-resolution rows).
    pub fn add(&mut self, colour: &[[f32; 3]], weight: &[[f32; 1]]) {
        let top = self.levels.len() - 1;
        // The current level's colour and weight: the caller's buffers at the finest level,
        // then the reduced levels.
        let (mut g_own, mut w_own): (Vec<[f32; 3]>, Vec<[f32; 1]>) = (Vec::new(), Vec::new());
        for l in 0..=top {
            let (g, w): (&[[f32; 3]], &[[f32; 1]]) = if l == 0 {
                (colour, weight)
            } else {
                (&g_own, &w_own)
            };
            let grid = self.levels[l].0;
            let fw = grid.width;
            if l < top {
                let ((half, g_next), (_, w_next)) =
                    rayon::join(|| reduce(grid, g), || reduce(grid, w));
                let (_, num, den) = &mut self.levels[l];
                // The band is g − expand(g_next), weighted by this level's weight.
                let (g_ref, w_ref) = (g, w);
                expand_rows(
                    half,
                    &g_next,
                    grid,
                    num.par_chunks_mut(fw).zip(den.par_chunks_mut(fw)),
                    |y, up, (num, den)| {
                        let (g, w) = (&g_ref[y * fw..], &w_ref[y * fw..]);
                        for x in 0..fw {
                            let a = w[x][0];
                            if a != 0.0 {
                                for c in 0..3 {
                                    num[x][c] += a * (g[x][c] - up[x][c]);
                                }
                                den[x][0] += a;
                            }
                        }
                    },
                );
                g_own = g_next;
                w_own = w_next;
            } else {
                let (_, num, den) = &mut self.levels[l];
                num.par_iter_mut()
                    .zip(den.par_iter_mut())
                    .zip(g.par_iter().zip(w.par_iter()))
                    .for_each(|((num, den), (g, w))| {
                        let a = w[0];
                        for c in 0..3 {
                            num[c] += a * g[c];
                        }
                        den[0] += a;
                    });
            }
        }
    }

    /// Divides each band by its weight (0 where no view has weight) and collapses the
    /// pyramid into the finest level.
    pub fn collapse(self) -> Vec<[f32; 3]> {
        fn band(n: [f32; 3], d: [f32; 1]) -> [f32; 3] {
            if d[0] > 1e-12 {
                let s = 1.0 / d[0];
                [n[0] * s, n[1] * s, n[2] * s]
            } else {
                [0.0; 3]
            }
        }
        let mut levels = self.levels;
        let (mut grid, num, den) = levels.pop().expect("at least one level");
        let mut out: Vec<[f32; 3]> = num
            .par_iter()
            .zip(&den)
            .map(|(&n, &d)| band(n, d))
            .collect();
        while let Some((fine, mut num, den)) = levels.pop() {
            // The finer band, divided by its weight in place, plus the expanded result.
            let fw = fine.width;
            expand_rows(
                grid,
                &out,
                fine,
                num.par_chunks_mut(fw).zip(den.par_chunks(fw)),
                |_, up, (num, den)| {
                    for x in 0..fw {
                        let b = band(num[x], den[x]);
                        num[x] = [b[0] + up[x][0], b[1] + up[x][1], b[2] + up[x][2]];
                    }
                },
            );
            out = num;
            grid = fine;
        }
        out
    }
}

/// Grows the texels outside `inside` by up to `rings` rings (8-neighbourhood), each new
/// texel copying the colour of the texel it grew from (the first one, in a fixed order),
/// so the gutter around a UV island repeats the island's edge texels.
pub(super) fn dilate(grid: Grid, colour: &mut [[f32; 3]], inside: &[bool], rings: u32) {
    let mut done = inside.to_vec();
    // In index order (rayon's collect keeps it).
    let mut frontier: Vec<usize> = (0..grid.len())
        .into_par_iter()
        .filter(|&i| inside[i] && grid.neighbours(i).any(|j| !inside[j]))
        .collect();
    for _ in 0..rings {
        if frontier.is_empty() {
            break;
        }
        let mut next = Vec::new();
        for &i in &frontier {
            for j in grid.neighbours(i) {
                if !done[j] {
                    done[j] = true;
                    colour[j] = colour[i];
                    next.push(j);
                }
            }
        }
        frontier = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: Grid = Grid {
        width: 16,
        height: 8,
        wrap_x: false,
    };

    #[test]
    fn chamfer_distance_is_exact_along_axes_and_wraps() {
        let mut source = vec![false; G.len()];
        source[3 * 16 + 2] = true;
        let d = chamfer_distance(G, &source);
        assert_eq!(d[3 * 16 + 9], 7.0);
        assert!((d[5 * 16 + 4] - 2.0 * SQRT_2).abs() < 1e-6);
        let wrapped = Grid { wrap_x: true, ..G };
        let d = chamfer_distance(wrapped, &source);
        assert_eq!(d[3 * 16 + 15], 3.0);
    }

    #[test]
    fn laplacian_collapse_reconstructs_one_view() {
        let colour: Vec<[f32; 3]> = (0..G.len())
            .map(|i| [(i % 7) as f32, (i % 5) as f32 * 0.5, (i / 16) as f32])
            .collect();
        for wrap_x in [false, true] {
            let g = Grid { wrap_x, ..G };
            let mut blend = BlendPyramid::new(g, 3);
            blend.add(&colour, &vec![[1.0]; g.len()]);
            let out = blend.collapse();
            for (a, b) in out.iter().zip(&colour) {
                for c in 0..3 {
                    assert!((a[c] - b[c]).abs() < 1e-4, "{a:?} {b:?}");
                }
            }
        }
    }

    #[test]
    fn push_pull_keeps_known_and_fills_smoothly() {
        let mut colour = vec![[0.0f32; 3]; G.len()];
        let mut known = vec![false; G.len()];
        for y in 0..8 {
            for x in 0..4 {
                colour[y * 16 + x] = [1.0, 0.5, 0.25];
                known[y * 16 + x] = true;
            }
        }
        push_pull(G, &mut colour, &known);
        assert!(colour.iter().all(|c| *c == [1.0, 0.5, 0.25]));
    }

    #[test]
    fn dilation_copies_edge_texels() {
        let mut colour = vec![[0.0f32; 3]; G.len()];
        let mut inside = vec![false; G.len()];
        inside[4 * 16 + 8] = true;
        colour[4 * 16 + 8] = [0.3, 0.2, 0.1];
        dilate(G, &mut colour, &inside, 2);
        assert_eq!(colour[2 * 16 + 10], [0.3, 0.2, 0.1]);
        assert_eq!(colour[16 + 8], [0.0; 3]);
    }
}
