//! Region-wise thinning of the feature points into nested levels X_1 ⊂ X_2 ⊂ … ⊂ X_L = X
//! (paper §4.1 step 1; Floater–Iske; SPEC §3.4).
//!
//! Neighbours: SPEC §3.4 prefers Delaunay neighbours in the cylindrical chart; this
//! implementation uses the SPEC's fallback, the `neighbours` (default 6) Euclidean
//! nearest neighbours *within the same region* among the points still present,
//! recomputed after every removal.
//!
//! Removal rule (the paper's, strict Pareto): x is removed from region F if for every
//! other y in F, d_min(x) < d_min(y) and d_max(x) < d_max(y), where d_min/d_max are the
//! distances to the nearest/farthest of x's neighbours. Without such a winner the
//! fallback takes argmin d_min, ties → smaller d_max → lower index. Regions are visited
//! in ascending id; each removes at most `cap_per_region` points per pass and never
//! goes below `min_per_region`. A pass that removes nothing relaxes the minimum by one.
//! Everything is deterministic.

use nalgebra::Point3;

use super::{RbfError, validate_centres};

/// Thinning parameters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ThinningConfig {
    /// Sizes of the coarser levels, from the finest down, strictly decreasing and
    /// smaller than the number of points (default [36, 28], the paper's 48 → 36 → 28).
    pub targets: Vec<usize>,
    /// Maximum removals per region per pass (default 1).
    pub cap_per_region: usize,
    /// Points a region keeps before relaxation (default 2).
    pub min_per_region: usize,
    /// Nearest neighbours within the region that define d_min/d_max (default 6).
    pub neighbours: usize,
}

impl Default for ThinningConfig {
    fn default() -> Self {
        ThinningConfig {
            targets: vec![36, 28],
            cap_per_region: 1,
            min_per_region: 2,
            neighbours: 6,
        }
    }
}

/// Nested index sets: `levels[0]` is the coarsest, the last is every index 0..n; each
/// is ascending and contained in the next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Levels {
    pub levels: Vec<Vec<usize>>,
}

impl Levels {
    /// One level holding all n points (single-level multilevel = plain CSRBF).
    pub fn single(n: usize) -> Levels {
        Levels {
            levels: vec![(0..n).collect()],
        }
    }
}

/// Thins `points` (with region id `regions[i]` per point) to the configured targets.
///
/// Errors: `LengthMismatch` (regions vs points), `TooFewPoints`, `NonFinite`,
/// `DuplicateCentres`, `InvalidConfig` (targets not strictly decreasing below n, zero
/// cap or neighbours). Cost O(targets · n² · k) for n points, k neighbours: trivial
/// for 48.
pub fn thin(
    points: &[Point3<f64>],
    regions: &[u8],
    config: &ThinningConfig,
) -> Result<Levels, RbfError> {
    thin_mirrored(points, regions, &vec![None; points.len()], config)
}

/// [`thin`] for a mirror-symmetric point set: `mirror[i]` is the index of point i's
/// mirror partner (`None` on the midline). A point and its partner leave together, so
/// mirror-symmetric input gives mirror-symmetric levels; when only one more point may
/// go, a midline point is taken. Should no midline point be left to take, single
/// sided points go (the levels are then no longer symmetric).
pub fn thin_mirrored(
    points: &[Point3<f64>],
    regions: &[u8],
    mirror: &[Option<usize>],
    config: &ThinningConfig,
) -> Result<Levels, RbfError> {
    if mirror.len() != points.len() || mirror.iter().flatten().any(|&m| m >= points.len()) {
        return Err(RbfError::InvalidConfig(format!(
            "mirror table has {} entries (or an index out of range) for {} points",
            mirror.len(),
            points.len()
        )));
    }
    if regions.len() != points.len() {
        return Err(RbfError::LengthMismatch {
            centres: points.len(),
            values: regions.len(),
        });
    }
    validate_centres(points)?;
    let n = points.len();
    let mut bound = n;
    for &t in &config.targets {
        if t >= bound || t == 0 {
            return Err(RbfError::InvalidConfig(format!(
                "thinning targets must be strictly decreasing, positive and below {n}: {:?}",
                config.targets
            )));
        }
        bound = t;
    }
    if config.cap_per_region == 0 || config.neighbours == 0 {
        return Err(RbfError::InvalidConfig(
            "cap_per_region and neighbours must be positive".into(),
        ));
    }
    let mut region_ids: Vec<u8> = regions.to_vec();
    region_ids.sort_unstable();
    region_ids.dedup();

    let mut alive = vec![true; n];
    let mut count = n;
    let mut recorded = vec![(0..n).collect::<Vec<_>>()];
    for &target in &config.targets {
        let mut min_keep = config.min_per_region;
        let mut allow_single = false;
        while count > target {
            let mut removed_any = false;
            for &region in &region_ids {
                let mut removed_here = 0;
                while removed_here < config.cap_per_region && count > target {
                    let partner = |i: usize| mirror[i].filter(|&m| alive[m] && m != i);
                    // With one point left to remove, only a midline point keeps symmetry.
                    let one_left = count == target + 1 && !allow_single;
                    let members: Vec<usize> = (0..n)
                        .filter(|&i| alive[i] && regions[i] == region)
                        .collect();
                    if members.len() <= min_keep {
                        break;
                    }
                    let candidates: Vec<usize> = if one_left {
                        members
                            .iter()
                            .copied()
                            .filter(|&i| partner(i).is_none())
                            .collect()
                    } else {
                        members.clone()
                    };
                    if candidates.is_empty() {
                        break;
                    }
                    let victim =
                        choose_victim_among(points, &members, &candidates, config.neighbours);
                    let pair = if allow_single { None } else { partner(victim) };
                    alive[victim] = false;
                    count -= 1;
                    if let Some(m) = pair {
                        alive[m] = false;
                        count -= 1;
                    }
                    removed_here += 1;
                    removed_any = true;
                }
                if count == target {
                    break;
                }
            }
            if !removed_any {
                // Every region is at its minimum: relax it (SPEC §3.4). min_keep = 0
                // always lets a non-empty region lose a point; if even that finds no
                // midline point to take, give up symmetry, so this terminates.
                if min_keep == 0 {
                    allow_single = true;
                }
                min_keep = min_keep.saturating_sub(1);
            }
        }
        recorded.push((0..n).filter(|&i| alive[i]).collect());
    }
    recorded.reverse();
    Ok(Levels { levels: recorded })
}

/// The point of `candidates` (a subset of `members`, ascending, ≥ 1) to remove, with
/// neighbours taken among `members`.
fn choose_victim_among(
    points: &[Point3<f64>],
    members: &[usize],
    candidates: &[usize],
    k: usize,
) -> usize {
    let stats: Vec<(f64, f64)> = candidates
        .iter()
        .map(|&i| neighbour_range(points, members, i, k))
        .collect();
    let members = candidates;
    // Strict Pareto winner: strictly smaller in both d_min and d_max than every other.
    for (a, &(dmin_a, dmax_a)) in stats.iter().enumerate() {
        let dominates_all = stats
            .iter()
            .enumerate()
            .all(|(b, &(dmin_b, dmax_b))| a == b || (dmin_a < dmin_b && dmax_a < dmax_b));
        if dominates_all {
            return members[a];
        }
    }
    // Fallback: smallest d_min, then smallest d_max, then lowest index (members is
    // ascending and min_by keeps the first of equals).
    let best = (0..members.len())
        .min_by(|&a, &b| {
            stats[a]
                .0
                .total_cmp(&stats[b].0)
                .then(stats[a].1.total_cmp(&stats[b].1))
        })
        .expect("members is not empty");
    members[best]
}

/// (d_min, d_max) over the k nearest other members of point `i` (ties by index);
/// (+∞, +∞) when it has no other member, so a lone point is never preferred.
fn neighbour_range(points: &[Point3<f64>], members: &[usize], i: usize, k: usize) -> (f64, f64) {
    let mut d: Vec<(f64, usize)> = members
        .iter()
        .filter(|&&j| j != i)
        .map(|&j| ((points[i] - points[j]).norm(), j))
        .collect();
    if d.is_empty() {
        return (f64::INFINITY, f64::INFINITY);
    }
    d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    d.truncate(k);
    (d[0].0, d[d.len() - 1].0)
}
