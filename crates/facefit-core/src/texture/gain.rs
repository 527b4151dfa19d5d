//! Exposure compensation between views (SPEC §6.2, last paragraph): one gain per view
//! and colour channel, fitted by least squares so that where two views see the same
//! texels their gained mean colours agree.
//!
//! For every pair of views (k, l) with overlap weight `W_kl` and weighted mean colours
//! `m_kl` (view k's samples) and `m_lk` (view l's), per channel:
//! `min Σ_{k<l} W_kl (g_k m_kl − g_l m_lk)² + δ Σ_k (g_k − 1)²`, with `δ` a vanishing
//! fraction of the largest diagonal term: it only settles the overall scale (and the
//! gains of views that overlap no other view), which is then fixed by dividing by the
//! median gain of the overlapping views. The median as gauge keeps the exposure of the
//! majority of the photos: one over- or under-exposed photo is corrected towards the
//! others instead of shifting them all.

use nalgebra::{DMatrix, DVector};

/// Gains are clamped to this range (a wider correction means the overlap lied).
pub(super) const GAIN_RANGE: (f32, f32) = (0.2, 5.0);

/// Weighted overlap sums for every pair of views.
pub(super) struct Overlaps {
    views: usize,
    /// Per pair `k * views + l` (k < l): total weight, and the weighted colour sums of
    /// view k and of view l.
    weight: Vec<f64>,
    sums: Vec<[[f64; 3]; 2]>,
}

impl Overlaps {
    pub fn new(views: usize) -> Overlaps {
        Overlaps {
            views,
            weight: vec![0.0; views * views],
            sums: vec![[[0.0; 3]; 2]; views * views],
        }
    }

    /// One texel seen by views `k < l` with colours `ck`, `cl`, counted with weight `w`.
    pub fn add(&mut self, k: usize, l: usize, w: f64, ck: [f32; 3], cl: [f32; 3]) {
        debug_assert!(k < l && l < self.views);
        let i = k * self.views + l;
        self.weight[i] += w;
        for c in 0..3 {
            self.sums[i][0][c] += w * f64::from(ck[c]);
            self.sums[i][1][c] += w * f64::from(cl[c]);
        }
    }

    /// Adds the sums of `other` (over the same views) to these.
    pub fn merge(&mut self, other: &Overlaps) {
        debug_assert_eq!(self.views, other.views);
        for (a, b) in self.weight.iter_mut().zip(&other.weight) {
            *a += b;
        }
        for (a, b) in self.sums.iter_mut().zip(&other.sums) {
            for (a, b) in a.iter_mut().zip(b) {
                for (a, b) in a.iter_mut().zip(b) {
                    *a += b;
                }
            }
        }
    }

    /// The gain of every view and channel; 1 for views without overlap, and for all
    /// views when the overlaps do not determine them.
    pub fn gains(&self) -> Vec<[f32; 3]> {
        let n = self.views;
        let mut gains = vec![[1.0f32; 3]; n];
        let mut overlapping = vec![false; n];
        for k in 0..n {
            for l in k + 1..n {
                if self.weight[k * n + l] > 0.0 {
                    overlapping[k] = true;
                    overlapping[l] = true;
                }
            }
        }
        if !overlapping.iter().any(|&o| o) {
            return gains;
        }
        for c in 0..3 {
            if let Some(g) = self.channel_gains(c, &overlapping) {
                for (gain, g) in gains.iter_mut().zip(g) {
                    gain[c] = g;
                }
            }
        }
        gains
    }

    /// The gains of channel `c` (1 for views that overlap no other), or `None` when the
    /// overlaps do not determine them.
    fn channel_gains(&self, c: usize, overlapping: &[bool]) -> Option<Vec<f32>> {
        let n = self.views;
        let mut a = DMatrix::<f64>::zeros(n, n);
        for k in 0..n {
            for l in k + 1..n {
                let i = k * n + l;
                let w = self.weight[i];
                if w <= 0.0 {
                    continue;
                }
                let (mk, ml) = (self.sums[i][0][c] / w, self.sums[i][1][c] / w);
                a[(k, k)] += w * mk * mk;
                a[(l, l)] += w * ml * ml;
                a[(k, l)] -= w * mk * ml;
                a[(l, k)] -= w * mk * ml;
            }
        }
        let scale = (0..n).map(|k| a[(k, k)]).fold(0.0, f64::max);
        if !(scale.is_finite() && scale > 0.0) {
            return None;
        }
        let delta = 1e-9 * scale;
        for k in 0..n {
            a[(k, k)] += delta;
        }
        let b = DVector::from_element(n, delta);
        let g = a.cholesky()?.solve(&b);
        let mut sorted: Vec<f64> = (0..n).filter(|&k| overlapping[k]).map(|k| g[k]).collect();
        sorted.sort_by(f64::total_cmp);
        let m = sorted.len();
        let median = if m % 2 == 1 {
            sorted[m / 2]
        } else {
            (sorted[m / 2 - 1] + sorted[m / 2]) / 2.0
        };
        if !(median.is_finite() && median > 0.0) {
            return None;
        }
        Some(
            (0..n)
                .map(|k| {
                    if overlapping[k] {
                        ((g[k] / median) as f32).clamp(GAIN_RANGE.0, GAIN_RANGE.1)
                    } else {
                        1.0
                    }
                })
                .collect(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_inverse_exposures_with_the_median_as_gauge() {
        // Five views of the same grey; view 1 is 1.4× brighter, view 4 has a blue cast.
        let exposure = [
            [1.0, 1.0, 1.0],
            [1.4, 1.4, 1.4],
            [1.0, 1.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.9, 0.95, 1.2],
        ];
        let base = [0.3f32, 0.4, 0.5];
        let seen = |k: usize| -> [f32; 3] { std::array::from_fn(|c| base[c] * exposure[k][c]) };
        let mut o = Overlaps::new(5);
        // A chain of neighbouring views, as around a head.
        for (k, l) in [(0, 1), (0, 2), (1, 3), (2, 4), (3, 4)] {
            o.add(k, l, 10.0, seen(k), seen(l));
        }
        let g = o.gains();
        for k in 0..5 {
            for c in 0..3 {
                let want = 1.0 / exposure[k][c];
                assert!((g[k][c] - want).abs() < 1e-4, "view {k} channel {c}: {g:?}");
            }
        }
    }
}
