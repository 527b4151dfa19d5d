//! The paper's 8 functional regions of the face plus `Rest`, and the geodesic labelling
//! that derives a region per template position from labelled seed points.
//!
//! The numeric ids are a public contract: they are the values of the `_REGION` vertex
//! attribute in every GLB facefit writes.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use crate::mesh::Mesh;

/// A functional region. "Left" is the subject's left (+X in facefit's head frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Region {
    /// Scalp, back of the head, ears, neck, and everything not in a face region.
    Rest = 0,
    Forehead = 1,
    LeftEye = 2,
    RightEye = 3,
    LeftCheek = 4,
    RightCheek = 5,
    Nose = 6,
    /// Upper lip and the maxilla: upper teeth and gums move with it.
    UpperJaw = 7,
    /// Lower lip, chin and mandible: lower teeth, gums and tongue move with it.
    LowerJaw = 8,
}

impl Region {
    pub const ALL: [Region; 9] = [
        Region::Rest,
        Region::Forehead,
        Region::LeftEye,
        Region::RightEye,
        Region::LeftCheek,
        Region::RightCheek,
        Region::Nose,
        Region::UpperJaw,
        Region::LowerJaw,
    ];

    pub fn id(self) -> u8 {
        self as u8
    }

    pub fn from_id(id: u8) -> Option<Region> {
        Region::ALL.get(usize::from(id)).copied()
    }

    /// Wire name (`rest`, `forehead`, `left_eye`, …).
    pub fn name(self) -> &'static str {
        match self {
            Region::Rest => "rest",
            Region::Forehead => "forehead",
            Region::LeftEye => "left_eye",
            Region::RightEye => "right_eye",
            Region::LeftCheek => "left_cheek",
            Region::RightCheek => "right_cheek",
            Region::Nose => "nose",
            Region::UpperJaw => "upper_jaw",
            Region::LowerJaw => "lower_jaw",
        }
    }

    /// The region on the other side of the face (itself for midline regions).
    pub fn mirror(self) -> Region {
        match self {
            Region::LeftEye => Region::RightEye,
            Region::RightEye => Region::LeftEye,
            Region::LeftCheek => Region::RightCheek,
            Region::RightCheek => Region::LeftCheek,
            r => r,
        }
    }
}

/// Undirected edge graph over a mesh's *positions* (so UV seams do not cut it), with
/// Euclidean edge lengths, restricted to the triangles a filter accepts.
#[derive(Debug, Clone)]
pub struct EdgeGraph {
    start: Vec<usize>,
    neighbours: Vec<(u32, f64)>,
}

impl EdgeGraph {
    /// Builds the graph from the triangles `t` for which `keep(t)` holds.
    pub fn new(mesh: &Mesh, keep: impl Fn(usize) -> bool) -> Self {
        let n = mesh.positions.len();
        let kept = || {
            mesh.triangles
                .iter()
                .enumerate()
                .filter(|&(t, _)| keep(t))
                .flat_map(|(_, tri)| {
                    let p = tri.map(|v| mesh.vertex_position[v as usize]);
                    [(p[0], p[1]), (p[1], p[2]), (p[2], p[0])]
                })
                .filter(|(a, b)| a != b)
        };
        // Bucket both directions of every edge by their first end, then sort and dedup
        // each (short) row: the rows come out as a sort of all edges would give them.
        let mut start = vec![0usize; n + 1];
        for (a, b) in kept() {
            start[a as usize + 1] += 1;
            start[b as usize + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let mut fill = start.clone();
        let mut ends = vec![0u32; start[n]];
        for (a, b) in kept() {
            for (from, to) in [(a, b), (b, a)] {
                ends[fill[from as usize]] = to;
                fill[from as usize] += 1;
            }
        }
        // Each row sorted and deduplicated on its own, in parallel.
        let mut rows: Vec<&mut [u32]> = Vec::with_capacity(n);
        let mut rest = ends.as_mut_slice();
        for p in 0..n {
            let (row, tail) = rest.split_at_mut(start[p + 1] - start[p]);
            rows.push(row);
            rest = tail;
        }
        let distinct: Vec<usize> = rows
            .par_iter_mut()
            .map(|row| {
                row.sort_unstable();
                let mut kept = 0;
                for k in 0..row.len() {
                    if k == 0 || row[k] != row[kept - 1] {
                        row[kept] = row[k];
                        kept += 1;
                    }
                }
                kept
            })
            .collect();
        let neighbours: Vec<(u32, f64)> = (0..n)
            .into_par_iter()
            .flat_map_iter(|p| {
                let row = &ends[start[p]..start[p] + distinct[p]];
                row.iter()
                    .map(move |&q| (q, (mesh.positions[p] - mesh.positions[q as usize]).norm()))
            })
            .collect();
        start[0] = 0;
        for p in 0..n {
            start[p + 1] = start[p] + distinct[p];
        }
        Self { start, neighbours }
    }

    pub fn neighbours(&self, p: usize) -> &[(u32, f64)] {
        &self.neighbours[self.start[p]..self.start[p + 1]]
    }

    /// Multi-source Dijkstra: for every position, the geodesic (edge-path) distance to
    /// the nearest seed and the index of that seed; `(inf, u32::MAX)` where unreachable.
    /// Ties go to the lower seed index, so the result is deterministic.
    pub fn nearest_seed(&self, seeds: &[u32]) -> Vec<(f64, u32)> {
        let n = self.start.len() - 1;
        let mut best = vec![(f64::INFINITY, u32::MAX); n];
        let mut heap = BinaryHeap::new();
        for (s, &p) in seeds.iter().enumerate() {
            let entry = (0.0, s as u32);
            if (p as usize) < n && entry_less(entry, best[p as usize]) {
                best[p as usize] = entry;
                heap.push(Visit(0.0, s as u32, p));
            }
        }
        while let Some(Visit(d, s, p)) = heap.pop() {
            if (d, s) != best[p as usize] {
                continue;
            }
            for &(q, w) in self.neighbours(p as usize) {
                let cand = (d + w, s);
                if entry_less(cand, best[q as usize]) {
                    best[q as usize] = cand;
                    heap.push(Visit(cand.0, s, q));
                }
            }
        }
        best
    }
}

fn entry_less(a: (f64, u32), b: (f64, u32)) -> bool {
    a.0 < b.0 || (a.0 == b.0 && a.1 < b.1)
}

/// Heap entry ordered so that the smallest distance (then seed) pops first.
#[derive(PartialEq)]
struct Visit(f64, u32, u32);

impl Eq for Visit {}

impl Ord for Visit {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .0
            .total_cmp(&self.0)
            .then_with(|| other.1.cmp(&self.1))
            .then_with(|| other.2.cmp(&self.2))
    }
}

impl PartialOrd for Visit {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// A labelled seed for [`label_by_nearest_seed`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seed {
    pub position: u32,
    pub region: Region,
    /// Geodesic distance (model units) up to which the seed claims positions.
    pub reach: f64,
}

/// Labels each position with the region of its geodesically nearest seed, or `Rest`
/// when it lies beyond that seed's reach or is unreachable (SPEC §4.1 step 1).
pub fn label_by_nearest_seed(graph: &EdgeGraph, seeds: &[Seed]) -> Vec<Region> {
    let positions: Vec<u32> = seeds.iter().map(|s| s.position).collect();
    graph
        .nearest_seed(&positions)
        .into_iter()
        .map(|(d, s)| match seeds.get(s as usize) {
            Some(seed) if d <= seed.reach => seed.region,
            _ => Region::Rest,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Part;
    use nalgebra::Point3;

    /// A strip of `n` unit squares along X, two triangles each.
    fn strip(n: usize) -> Mesh {
        let mut m = Mesh::default();
        for i in 0..=n {
            m.positions.push(Point3::new(i as f64, 0.0, 0.0));
            m.positions.push(Point3::new(i as f64, 1.0, 0.0));
        }
        m.vertex_position = (0..m.positions.len() as u32).collect();
        for i in 0..n as u32 {
            let (a, b, c, d) = (2 * i, 2 * i + 2, 2 * i + 3, 2 * i + 1);
            m.triangles.push([a, b, c]);
            m.triangles.push([a, c, d]);
            m.smoothing_groups.extend([1, 1]);
        }
        m.parts.push(Part {
            name: "strip".into(),
            material: None,
            triangles: 0..2 * n,
        });
        m
    }

    #[test]
    fn ids_are_the_published_contract() {
        let expected = [
            "rest",
            "forehead",
            "left_eye",
            "right_eye",
            "left_cheek",
            "right_cheek",
            "nose",
            "upper_jaw",
            "lower_jaw",
        ];
        for (id, name) in expected.iter().enumerate() {
            let r = Region::from_id(id as u8).unwrap();
            assert_eq!(r.name(), *name);
            assert_eq!(r.id() as usize, id);
        }
        assert_eq!(Region::from_id(9), None);
    }

    #[test]
    fn rows_are_the_sorted_distinct_edge_ends_of_the_kept_triangles() {
        let mut m = strip(5);
        // A degenerate triangle and one repeated with the other winding.
        m.triangles.push([4, 4, 5]);
        m.triangles.push([0, 3, 2]);
        m.smoothing_groups.extend([1, 1]);
        let keep = |t: usize| t != 3;
        let g = EdgeGraph::new(&m, keep);
        let mut expected = vec![std::collections::BTreeSet::new(); m.positions.len()];
        for (_, tri) in m.triangles.iter().enumerate().filter(|&(t, _)| keep(t)) {
            for (a, b) in [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])] {
                if a != b {
                    expected[a as usize].insert(b);
                    expected[b as usize].insert(a);
                }
            }
        }
        for (p, want) in expected.iter().enumerate() {
            let got: Vec<u32> = g.neighbours(p).iter().map(|&(q, _)| q).collect();
            assert_eq!(
                got,
                want.iter().copied().collect::<Vec<_>>(),
                "position {p}"
            );
            for &(q, d) in g.neighbours(p) {
                assert_eq!(d, (m.positions[p] - m.positions[q as usize]).norm());
            }
        }
    }

    #[test]
    fn geodesic_distances_follow_edges() {
        let m = strip(4);
        let g = EdgeGraph::new(&m, |_| true);
        let d = g.nearest_seed(&[0]);
        assert_eq!(d[0], (0.0, 0));
        assert!((d[8].0 - 4.0).abs() < 1e-12); // along the bottom edge
        assert!((d[3].0 - 2f64.sqrt()).abs() < 1e-12); // one diagonal
    }

    #[test]
    fn labels_split_between_seeds_and_cap_to_rest() {
        let m = strip(6);
        let g = EdgeGraph::new(&m, |_| true);
        let seeds = [
            Seed {
                position: 0,
                region: Region::Nose,
                reach: 2.5,
            },
            Seed {
                position: 12,
                region: Region::Forehead,
                reach: 2.5,
            },
        ];
        let labels = label_by_nearest_seed(&g, &seeds);
        assert_eq!(labels[0], Region::Nose);
        assert_eq!(labels[2], Region::Nose);
        assert_eq!(labels[12], Region::Forehead);
        assert_eq!(labels[6], Region::Rest); // 3 from both seeds, beyond the cap
    }

    #[test]
    fn filtered_triangles_disconnect_the_graph() {
        let m = strip(4);
        let g = EdgeGraph::new(&m, |t| t < 4); // first two squares only
        let d = g.nearest_seed(&[0]);
        assert!(d[8].0.is_infinite());
    }
}
