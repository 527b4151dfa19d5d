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
    pub fn col(&self, x: isize) -> usize {
        let w = self.width as isize;
        if self.wrap_x {
            x.rem_euclid(w) as usize
        } else {
            x.clamp(0, w - 1) as usize
        }
    }

    /// Row `y` after clamping.
    pub fn row(&self, y: isize) -> usize {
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
}

/// Chamfer distance (steps 1 and √2) in texels from every texel to the nearest
/// `source` texel; infinite where there is none. Two raster passes (forward, backward);
/// with wrapped columns the pair runs twice so distances propagate across the wrap.
///
/// Each row of a pass is done in two steps: first the terms from the previous row (final
/// for this pass, so this step vectorises), then the scan along the row, in doubling
/// steps ([`chamfer_in_place`]).
#[cfg(test)]
fn chamfer_distance(grid: Grid, source: &[bool]) -> Vec<f32> {
    let mut d: Vec<f32> = source
        .iter()
        .map(|&s| if s { 0.0 } else { f32::INFINITY })
        .collect();
    chamfer_in_place(grid, &mut d, usize::MAX, &mut Vec::new());
    d
}

/// [`chamfer_distance`] on a grid holding 0 at the sources and infinity elsewhere,
/// in place, exact for distances below `reach` (≤ 2^k − 1 for the k doubling steps used):
/// the scan along each row propagates over at most `reach` texels, in doubling steps
/// that vectorise (`row[x] = min(row[x], row[x − s] + s)` for s = 1, 2, 4, …), instead
/// of one texel at a time. Larger distances come out at least as large as the exact
/// ones. `scratch` holds a copy of one row.
pub(super) fn chamfer_in_place(grid: Grid, d: &mut [f32], reach: usize, scratch: &mut Vec<f32>) {
    let (w, h) = (grid.width, grid.height);
    if w == 0 || h == 0 {
        return;
    }
    let wrap = grid.wrap_x && w > 1;
    let mut steps = Vec::new();
    let mut s = 1usize;
    while s < w && steps.iter().sum::<usize>() < reach.max(1) {
        steps.push(s);
        s *= 2;
    }
    let rounds = if grid.wrap_x { 2 } else { 1 };
    for _ in 0..rounds {
        // Forward: up-left, up, up-right, then left.
        for y in 0..h {
            let (before, rest) = d.split_at_mut(y * w);
            let row = &mut rest[..w];
            if y > 0 {
                let up = &before[(y - 1) * w..];
                vertical_terms(row, up, wrap);
            }
            for &s in &steps {
                shift_min(row, scratch, s, wrap, true);
            }
        }
        // Backward: down-right, down, down-left, then right.
        for y in (0..h).rev() {
            let (head, after) = d.split_at_mut((y + 1) * w);
            let row = &mut head[y * w..];
            if y + 1 < h {
                let down = &after[..w];
                vertical_terms(row, down, wrap);
            }
            for &s in &steps {
                shift_min(row, scratch, s, wrap, false);
            }
        }
    }
}

/// The pixels of a `width × height` grid (columns clamped, not wrapped) whose chamfer
/// distance ([`chamfer_distance`]: steps 1 and √2) to the nearest pixel `i` with
/// `source(i)` is below `margin`, as one bit per pixel: bit `x % 64` of word
/// `y · ⌈width / 64⌉ + x / 64`.
///
/// The chamfer ball of radius `margin` is an octagon: offset `(dx, dy)` lies in it when
/// `max(|dx|, |dy|) + (√2 − 1) · min(|dx|, |dy|) < margin`, so row offset `dy` reaches
/// the columns within a half-width `hw(dy)`, largest at `dy = 0`. The grid's rows are
/// grown along themselves by `hw(dy)` (in place, from the largest `|dy|` in to 0, each
/// width growing the last one's by shifted ORs, 64 pixels per word) and ORed into the
/// rows `dy` above and below: `O(margin · pixels / 64)` word operations, against
/// `O(pixels · log margin)` for the distance transform ([`chamfer_in_place`]) it
/// replaces, which costs more for the margins of a head in a photo (tens of pixels).
/// Measured on an elliptical head's background, as each ran in the fusion (the
/// transform on one thread per margin, these rows on both): 774×1075 pixels at 24 px,
/// 4.2 ms against 10.2; 2400×3000 at 90 px, 36 against 100 ms; only at the largest
/// margin the options allow on a head that large (300 px) is it slower, 103 against
/// 69 ms. It is that transform's threshold `d < margin` exactly, up to rounding of
/// distances within an `f32` rounding of the margin.
pub(super) fn near_sources(
    width: usize,
    height: usize,
    source: impl Fn(usize) -> bool + Sync,
    margin: f32,
) -> Vec<u64> {
    let words = width.div_ceil(64);
    let mut near = vec![0u64; words * height];
    let margin = f64::from(margin);
    if words == 0 || margin.is_nan() || margin <= 0.0 {
        return near;
    }
    // The half-width of row offset `dy`, if the ball reaches that row (past the row's
    // length it makes no difference).
    let half_width = |dy: usize| -> Option<usize> {
        let chamfer = |dx: usize| {
            let (lo, hi) = (dx.min(dy) as f64, dx.max(dy) as f64);
            (hi - lo) + lo * std::f64::consts::SQRT_2
        };
        (chamfer(0) < margin).then(|| {
            let mut dx = 0;
            while dx < width && chamfer(dx + 1) < margin {
                dx += 1;
            }
            dx
        })
    };
    let reach = (0..height)
        .take_while(|&dy| half_width(dy).is_some())
        .count();
    // The grown rows carry `pad` zero words on either side, at least the widest
    // half-width: a run grown past the grid's edge must stay whole for the next, wider
    // growth to be a run again.
    let pad = half_width(0).unwrap_or(0).div_ceil(64);
    let stride = words + 2 * pad;
    let mut grown = vec![0u64; stride * height];
    grown
        .par_chunks_mut(stride)
        .enumerate()
        .for_each(|(y, row)| {
            for (k, word) in row[pad..pad + words].iter_mut().enumerate() {
                let x0 = 64 * k;
                *word = (x0..(x0 + 64).min(width))
                    .fold(0, |m, x| m | (u64::from(source(y * width + x)) << (x - x0)));
            }
        });
    let mut width_now = 0;
    for dy in (0..reach).rev() {
        let target = half_width(dy).expect("within the reach");
        // Grow every row's runs from `[−a, a]` to `[−b, b]` about each source: one shift
        // each way by `m = b − a` joins up while `m ≤ 2a + 1`.
        while width_now < target {
            let m = (target - width_now).min(2 * width_now + 1);
            grown
                .par_chunks_mut(stride)
                .for_each_init(Vec::new, |copy, row| {
                    copy.clear();
                    copy.extend_from_slice(row);
                    for (i, word) in row.iter_mut().enumerate() {
                        *word |= shifted(copy, i, m as isize) | shifted(copy, i, -(m as isize));
                    }
                });
            width_now += m;
        }
        let grown = &grown;
        near.par_chunks_mut(words).enumerate().for_each(|(y, out)| {
            for y_src in [y.checked_sub(dy), Some(y + dy).filter(|&v| v < height)]
                .into_iter()
                .flatten()
            {
                let row = &grown[y_src * stride + pad..][..words];
                for (o, g) in out.iter_mut().zip(row) {
                    *o |= g;
                }
            }
        });
    }
    // The columns past the grid's last one may have been reached too.
    if !width.is_multiple_of(64) {
        let last = (1u64 << (width % 64)) - 1;
        for row in near.chunks_mut(words) {
            row[words - 1] &= last;
        }
    }
    near
}

/// Word `i` of the bit row `row` shifted by `s` columns (positive: towards larger
/// columns), with zeros shifted in.
fn shifted(row: &[u64], i: usize, s: isize) -> u64 {
    let word = |j: isize| -> u64 {
        usize::try_from(j)
            .ok()
            .and_then(|j| row.get(j))
            .copied()
            .unwrap_or(0)
    };
    let (q, r) = (s.div_euclid(64), s.rem_euclid(64) as u32);
    let i = i as isize;
    // Column c of the result is column c − s of the row.
    let (hi, lo) = (word(i - q), word(i - q - 1));
    if r == 0 {
        hi
    } else {
        (hi << r) | (lo >> (64 - r))
    }
}

/// `row[x] = min(row[x], row[x ∓ s] + s)` from a copy of the row (minus: `from_left`),
/// wrapping around or clamped away at the ends.
fn shift_min(row: &mut [f32], scratch: &mut Vec<f32>, s: usize, wrap: bool, from_left: bool) {
    let w = row.len();
    scratch.clear();
    scratch.extend_from_slice(row);
    let add = s as f32;
    if from_left {
        for (o, &v) in row[s..].iter_mut().zip(&scratch[..w - s]) {
            *o = o.min(v + add);
        }
        if wrap {
            for (o, &v) in row[..s].iter_mut().zip(&scratch[w - s..]) {
                *o = o.min(v + add);
            }
        }
    } else {
        for (o, &v) in row[..w - s].iter_mut().zip(&scratch[s..]) {
            *o = o.min(v + add);
        }
        if wrap {
            for (o, &v) in row[w - s..].iter_mut().zip(&scratch[..s]) {
                *o = o.min(v + add);
            }
        }
    }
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

/// The four texels and weights of a bilinear lookup at continuous texel coordinates
/// `(fx, fy)` (texel centres at integers; rows clamp, columns clamp or wrap).
#[derive(Debug, Clone, Copy)]
pub(super) struct Taps {
    pub index: [usize; 4],
    pub weight: [f32; 4],
}

/// The two texels and the weight of the second along one axis of a bilinear lookup.
#[derive(Debug, Clone, Copy)]
pub(super) struct AxisTaps {
    pub a: usize,
    pub b: usize,
    pub t: f32,
}

impl AxisTaps {
    /// The taps at continuous coordinate `f` (texel centres at integers), with `texel`
    /// clamping or wrapping an index onto the axis.
    fn at(f: f64, texel: impl Fn(isize) -> usize) -> AxisTaps {
        let f0 = f.floor();
        let i = f0 as isize;
        AxisTaps {
            a: texel(i),
            b: texel(i + 1),
            t: (f - f0) as f32,
        }
    }

    /// `(1 − t)·a + t·b` of the entries `per·a + g` and `per·b + g` of `data`: this
    /// axis's half of a bilinear lookup, on entries of `per` per texel.
    pub fn mix<const C: usize>(&self, data: &[[f32; C]], per: usize, g: usize) -> [f32; C] {
        let (a, b) = (&data[self.a * per + g], &data[self.b * per + g]);
        let s = 1.0 - self.t;
        std::array::from_fn(|c| s * a[c] + self.t * b[c])
    }
}

/// The rows `y.a` and `y.b` of `data` (a grid `width` texels wide, `per` entries per
/// texel) mixed as [`AxisTaps::mix`] does, into `out` (`width · per` entries): the
/// vertical half of the bilinear lookups of a finer grid's row, taken once for the
/// row so that each of its texels takes only the horizontal half. The lookup
/// `x.mix(out, per, g)` is that of [`Taps::of`] up to rounding, and exactly 0 where
/// every tap it weighs is 0.
pub(super) fn mix_rows<T: Copy + Into<f32>, const C: usize>(
    width: usize,
    data: &[[T; C]],
    per: usize,
    y: AxisTaps,
    out: &mut Vec<[f32; C]>,
) {
    let len = width * per;
    let (a, b) = (&data[y.a * len..][..len], &data[y.b * len..][..len]);
    let (s, t) = (1.0 - y.t, y.t);
    out.clear();
    out.extend(
        a.iter()
            .zip(b)
            .map(|(a, b)| std::array::from_fn(|c| s * a[c].into() + t * b[c].into())),
    );
}

impl Taps {
    pub fn at(grid: Grid, fx: f64, fy: f64) -> Taps {
        let x = AxisTaps::at(fx, |i| grid.col(i));
        let y = AxisTaps::at(fy, |i| grid.row(i));
        Taps::from_axes(grid, y, x)
    }

    /// Per column (or row) of a grid `fine_len` texels across (a whole multiple of
    /// `coarse`'s), the taps on `coarse` of its texel centre: with the ratio `r`, fine
    /// texel `i` sits at coarse coordinate `(i + 0.5)/r − 0.5`.
    pub fn upsampling(coarse: Grid, fine_len: usize, columns: bool) -> Vec<AxisTaps> {
        let across = if columns { coarse.width } else { coarse.height };
        debug_assert!(across > 0 && fine_len.is_multiple_of(across));
        let ratio = fine_len as f64 / across as f64;
        (0..fine_len)
            .map(|i| {
                let f = (i as f64 + 0.5) / ratio - 0.5;
                if columns {
                    AxisTaps::at(f, |x| coarse.col(x))
                } else {
                    AxisTaps::at(f, |y| coarse.row(y))
                }
            })
            .collect()
    }

    pub fn from_axes(grid: Grid, y: AxisTaps, x: AxisTaps) -> Taps {
        let w = grid.width;
        let (tx, ty) = (x.t, y.t);
        Taps {
            index: [y.a * w + x.a, y.a * w + x.b, y.b * w + x.a, y.b * w + x.b],
            weight: [
                (1.0 - tx) * (1.0 - ty),
                tx * (1.0 - ty),
                (1.0 - tx) * ty,
                tx * ty,
            ],
        }
    }

    /// The interpolated value of `data` (one entry per texel of the grid).
    pub fn of<const C: usize>(&self, data: &[[f32; C]]) -> [f32; C] {
        let mut out = [0.0; C];
        for (&i, &w) in self.index.iter().zip(&self.weight) {
            for (o, v) in out.iter_mut().zip(&data[i]) {
                *o += w * v;
            }
        }
        out
    }
}

/// Bilinear lookup at continuous texel coordinates (texel centres at integers).
fn bilinear<const C: usize>(grid: Grid, data: &[[f32; C]], fx: f64, fy: f64) -> [f32; C] {
    Taps::at(grid, fx, fy).of(data)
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
pub(super) const KERNEL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// One Gaussian pyramid step: blur with [`KERNEL`] and keep every second texel (coarse
/// texel `i` sits on fine texel `2i`), into `out` (resized to the coarser grid), with
/// `rows` as scratch for the horizontally filtered rows; returns the coarser grid. Rows
/// run in parallel; every value is computed exactly as by a sequential pass.
pub(super) fn reduce_into<const C: usize>(
    grid: Grid,
    src: &[[f32; C]],
    rows: &mut Vec<[f32; C]>,
    out: &mut Vec<[f32; C]>,
) -> Grid {
    let half = grid.half();
    let (w, hw) = (grid.width, half.width);
    rows.resize(hw * grid.height, [0.0; C]);
    rows.par_chunks_mut(hw).enumerate().for_each(|(y, out)| {
        reduce_line(grid, &src[y * w..(y + 1) * w], out);
    });
    out.resize(half.len(), [0.0; C]);
    let rows = &rows[..];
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
    half
}

/// The horizontal step of a reduce: `out[x] = Σ_m KERNEL[m] · line[2x + m − 2]` (columns
/// clamped or wrapped as `grid` says), for one row of `grid`.
pub(super) fn reduce_line<const C: usize>(grid: Grid, line: &[[f32; C]], out: &mut [[f32; C]]) {
    let w = line.len();
    let tap = |o: &mut [f32; C], x: usize, at: &dyn Fn(isize) -> [f32; C]| {
        let mut acc = [0.0f32; C];
        for (m, k) in KERNEL.iter().enumerate() {
            let s = at(2 * x as isize + m as isize - 2);
            for c in 0..C {
                acc[c] += k * s[c];
            }
        }
        *o = acc;
    };
    // Interior columns read line[2x − 2..=2x + 2] without clamping.
    let interior = 1..(w.saturating_sub(2) / 2).min(out.len());
    for (x, o) in out.iter_mut().enumerate() {
        if interior.contains(&x) {
            let s = &line[2 * x - 2..2 * x + 3];
            let mut acc = [0.0f32; C];
            for c in 0..C {
                acc[c] = KERNEL[0] * s[0][c]
                    + KERNEL[1] * s[1][c]
                    + KERNEL[2] * s[2][c]
                    + KERNEL[3] * s[3][c]
                    + KERNEL[4] * s[4][c];
            }
            *o = acc;
        } else {
            tap(o, x, &|i| line[grid.col(i)]);
        }
    }
}

/// The expand of `src` (on `coarse`) at fine texel `(x, y)` of the grid `coarse` halves:
/// the value [`expand_rows`] gives there.
pub(super) fn expand_at(coarse: Grid, src: &[[f32; 3]], x: usize, y: usize) -> [f32; 3] {
    let cw = coarse.width;
    let (jx, jy) = (x / 2, y / 2);
    if jx >= 1 && jy >= 1 && jx + 1 < cw && jy + 1 < coarse.height {
        // Away from the edges: no clamping, and the odd taps are two.
        let at = |r: usize, c: usize| src[r * cw + c];
        let row = |r: usize| -> [f32; 3] {
            if x.is_multiple_of(2) {
                let (a, b, c) = (at(r, jx - 1), at(r, jx), at(r, jx + 1));
                std::array::from_fn(|k| 0.125 * a[k] + 0.75 * b[k] + 0.125 * c[k])
            } else {
                let (a, b) = (at(r, jx), at(r, jx + 1));
                std::array::from_fn(|k| 0.5 * a[k] + 0.5 * b[k])
            }
        };
        return if y.is_multiple_of(2) {
            let (a, b, c) = (row(jy - 1), row(jy), row(jy + 1));
            std::array::from_fn(|k| 0.125 * a[k] + 0.75 * b[k] + 0.125 * c[k])
        } else {
            let (a, b) = (row(jy), row(jy + 1));
            std::array::from_fn(|k| 0.5 * a[k] + 0.5 * b[k])
        };
    }
    let tx = expand_taps(x);
    let mut out = [0.0f32; 3];
    for (jy, ky) in expand_taps(y) {
        if ky == 0.0 {
            continue;
        }
        let row = &src[coarse.row(jy) * cw..];
        let mut acc = [0.0f32; 3];
        for &(jx, kx) in &tx {
            let s = row[coarse.col(jx)];
            for c in 0..3 {
                acc[c] += kx * s[c];
            }
        }
        for c in 0..3 {
            out[c] += ky * acc[c];
        }
    }
    out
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
/// to `fine` with [`KERNEL`] interpolation; the inverse step of [`reduce_into`]. Each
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

/// The texels of `inside` with a texel outside it among their 8 neighbours (a
/// neighbour past a clamped edge does not count), in index order: where [`dilate`]
/// starts.
fn frontier(grid: Grid, inside: &[bool]) -> Vec<u32> {
    let (w, h) = (grid.width, grid.height);
    // Per row, whether each texel and its two neighbours along the row are all inside
    // (a missing neighbour past a clamped edge counts as inside): the frontier texels
    // are those inside whose 3×3 block is not, the rows above and below taken from the
    // same test. On bytes, so the loops vectorise.
    let run_inside = |y: usize, out: &mut Vec<u8>| {
        let row = &inside[y * w..(y + 1) * w];
        out.clear();
        out.extend(row.iter().map(|&v| u8::from(v)));
        if w > 1 {
            let (first, last) = (u8::from(row[0]), u8::from(row[w - 1]));
            let (left, right) = if grid.wrap_x { (last, first) } else { (1, 1) };
            for x in 1..w {
                out[x] &= u8::from(row[x - 1]);
            }
            out[0] &= left;
            for x in 0..w - 1 {
                out[x] &= u8::from(row[x + 1]);
            }
            out[w - 1] &= right;
        }
    };
    let rows: Vec<Vec<u32>> = (0..h)
        .into_par_iter()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(block, run), y| {
                run_inside(y, block);
                for r in [y.checked_sub(1), Some(y + 1).filter(|&r| r < h)]
                    .into_iter()
                    .flatten()
                {
                    run_inside(r, run);
                    for (b, &v) in block.iter_mut().zip(run.iter()) {
                        *b &= v;
                    }
                }
                let own = &inside[y * w..(y + 1) * w];
                (0..w)
                    .filter(|&x| own[x] && block[x] == 0)
                    .map(|x| (y * w + x) as u32) // a texture has at most 4096² texels
                    .collect()
            },
        )
        .collect();
    // In index order (rayon's collect keeps it).
    rows.into_iter().flatten().collect()
}

/// Grows the texels outside `inside` by up to `rings` rings (8-neighbourhood), each new
/// texel copying the colour of the texel it grew from (the first one, in a fixed order),
/// so the gutter around a UV island repeats the island's edge texels.
pub(super) fn dilate(grid: Grid, colour: &mut [[f32; 3]], inside: &[bool], rings: u32) {
    let mut done = inside.to_vec();
    let w = grid.width;
    let mut frontier = frontier(grid, inside);
    let mut next = Vec::new();
    for _ in 0..rings {
        if frontier.is_empty() {
            break;
        }
        next.clear();
        for &i in &frontier {
            let i = i as usize;
            let (x, y) = (i % w, i / w);
            let cols = [grid.left(x), Some(x), grid.right(x)];
            let c = colour[i];
            let mut visit = |r: usize, col: Option<usize>| {
                if let Some(col) = col {
                    let j = r * w + col;
                    if !done[j] {
                        done[j] = true;
                        colour[j] = c;
                        next.push(j as u32);
                    }
                }
            };
            if y > 0 {
                for col in cols {
                    visit(y - 1, col);
                }
            }
            visit(y, cols[0]);
            visit(y, cols[2]);
            if y + 1 < grid.height {
                for col in cols {
                    visit(y + 1, col);
                }
            }
        }
        std::mem::swap(&mut frontier, &mut next);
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
    fn mixed_rows_upsample_as_the_four_taps_do() {
        // A 4× finer grid over G, wrapping in x: each fine texel's value from the mixed
        // rows against the four taps, on data with a zero patch whose surroundings must
        // stay exactly 0 where no weighed tap is non-zero.
        let coarse = Grid { wrap_x: true, ..G };
        let per = 2;
        let data: Vec<[f32; 3]> = (0..coarse.len() * per)
            .map(|i| {
                let (x, y) = ((i / per) % 16, (i / per) / 16);
                if (4..8).contains(&x) && (2..5).contains(&y) {
                    [0.0; 3]
                } else {
                    [
                        (i as f32 * 0.37).sin(),
                        1.0 + i as f32 / 7.0,
                        (i % 5) as f32,
                    ]
                }
            })
            .collect();
        let (cols, rows) = (
            Taps::upsampling(coarse, 64, true),
            Taps::upsampling(coarse, 32, false),
        );
        let mut row = Vec::new();
        for &ty in &rows {
            mix_rows(coarse.width, &data, per, ty, &mut row);
            for &tx in &cols {
                let taps = Taps::from_axes(coarse, ty, tx);
                for g in 0..per {
                    let four: Vec<[f32; 3]> =
                        (0..coarse.len()).map(|i| data[i * per + g]).collect();
                    let (want, got) = (taps.of(&four), tx.mix(&row, per, g));
                    for c in 0..3 {
                        assert!((want[c] - got[c]).abs() <= 1e-6 * (1.0 + want[c].abs()));
                    }
                    let weighed_zero = taps
                        .index
                        .iter()
                        .zip(&taps.weight)
                        .all(|(&i, &w)| w == 0.0 || four[i] == [0.0; 3]);
                    assert_eq!(got == [0.0; 3], weighed_zero, "{ty:?} {tx:?}");
                }
            }
        }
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

    /// A grid's cells from a seed: each a source (or inside) with probability about
    /// `1 / density`.
    fn cells(len: usize, seed: u64, density: u64) -> Vec<bool> {
        let mut state = seed | 1;
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                state.is_multiple_of(density)
            })
            .collect()
    }

    proptest::proptest! {
        /// The pixels `near_sources` marks are those the distance transform puts below
        /// the margin, across word boundaries and at the grid's edges (margins within
        /// 10⁻³ of a distance are left out: there the two may round differently).
        #[test]
        fn near_sources_is_the_distance_threshold(
            width in 1usize..150,
            height in 1usize..40,
            seed in proptest::num::u64::ANY,
            density in 1u64..400,
            margin in -1.0f32..30.0,
        ) {
            let grid = Grid { width, height, wrap_x: false };
            let source = cells(grid.len(), seed, density);
            let distance = chamfer_distance(grid, &source);
            proptest::prop_assume!(distance.iter().all(|d| (d - margin).abs() > 1e-3));
            let near = near_sources(width, height, |i| source[i], margin);
            let words = width.div_ceil(64);
            proptest::prop_assert_eq!(near.len(), words * height);
            for y in 0..height {
                for k in 0..words {
                    let word = near[y * words + k];
                    for b in 0..64 {
                        let x = 64 * k + b;
                        let set = (word >> b) & 1 == 1;
                        if x >= width {
                            proptest::prop_assert!(!set, "bit past the row at ({}, {})", x, y);
                        } else {
                            let expected = distance[y * width + x] < margin;
                            proptest::prop_assert_eq!(set, expected, "({}, {})", x, y);
                        }
                    }
                }
            }
        }

        /// The frontier is every inside texel with an outside one among its 8
        /// neighbours (a neighbour past a clamped edge not counting, one across the
        /// wrap counting), in index order.
        #[test]
        fn frontier_is_the_inside_texels_next_to_outside_ones(
            width in 1usize..80,
            height in 1usize..12,
            wrap_x in proptest::bool::ANY,
            seed in proptest::num::u64::ANY,
            density in 1u64..6,
        ) {
            let grid = Grid { width, height, wrap_x };
            // Mostly inside, so that frontiers are sparse.
            let inside: Vec<bool> = cells(grid.len(), seed, density).iter().map(|&c| !c).collect();
            let expected: Vec<u32> = (0..grid.len())
                .filter(|&i| {
                    let (x, y) = (i % width, i / width);
                    let rows = [y.checked_sub(1), Some(y), Some(y + 1).filter(|&r| r < height)];
                    let cols = [grid.left(x), Some(x), grid.right(x)];
                    inside[i]
                        && rows.iter().flatten().any(|&r| {
                            cols.iter().flatten().any(|&c| !inside[r * width + c])
                        })
                })
                .map(|i| i as u32)
                .collect();
            proptest::prop_assert_eq!(frontier(grid, &inside), expected);
        }
    }
}
