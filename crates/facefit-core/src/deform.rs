//! Deforming a template by landmark displacements (SPEC §2–§4): the paper's region-wise,
//! hierarchical, compactly supported RBF interpolation, its paper-faithful multilevel
//! variant and the single-level Pighin baseline.
//!
//! Displacements are in template space (metres) and are *relative to the global pose*:
//! the fit pipeline removes the camera solve's similarity first (SPEC §5.3), and an
//! elastic edit has none. So no method adds a global affine term of its own except where
//! the method is defined with one (Pighin's `global` and the paper's per-level affine),
//! which is what keeps `regionwise` local: moving only the nose does not move the
//! forehead or the neck.

use std::collections::HashMap;

use nalgebra::{Point3, Vector3};

use crate::rbf::multilevel::{MultilevelConfig, fit_multilevel};
use crate::rbf::thinning::{Levels, ThinningConfig, thin_mirrored};
use crate::rbf::{Kernel, Polynomial, RbfError, pighin};
use crate::regions::{EdgeGraph, Region};
use crate::template::{PartKind, SchemeBinding, SurfacePoint, Template};

/// How to interpolate the landmark displacements over the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Per-region multilevel CSRBF interpolants blended by soft region weights (default).
    Regionwise,
    /// One multilevel CSRBF interpolant; regions only steer the thinning (the paper).
    Multilevel,
    /// Single-level Pighin interpolation with an affine term (the paper's baseline).
    Global,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Regionwise, Method::Multilevel, Method::Global];

    pub fn name(self) -> &'static str {
        match self {
            Method::Regionwise => "regionwise",
            Method::Multilevel => "multilevel",
            Method::Global => "global",
        }
    }

    pub fn from_name(name: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == name)
    }
}

/// Parameters of a deformation; `Default` gives SPEC §8's defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct DeformConfig {
    pub method: Method,
    pub thinning: ThinningConfig,
    pub multilevel: MultilevelConfig,
    /// Pighin kernel scale as a fraction of head height (`global`): φ(r) = e^(−r/c).
    pub pighin_scale: f64,
    /// Region blending band as a fraction of face width (`regionwise`).
    pub band: f64,
    /// Largest CSRBF support of the per-region interpolants, as a fraction of face width
    /// (`regionwise`): keeps each region's influence near the region.
    pub region_support: f64,
}

impl Default for DeformConfig {
    fn default() -> Self {
        Self {
            method: Method::Regionwise,
            thinning: ThinningConfig::default(),
            multilevel: MultilevelConfig::default(),
            pighin_scale: 0.3,
            band: 0.08,
            region_support: 0.15,
        }
    }
}

/// Why a deformation was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeformError {
    #[error("the template has no landmark scheme {0:?}")]
    UnknownScheme(String),
    #[error("landmark {name:?} is not in scheme {scheme}")]
    UnknownLandmark { scheme: String, name: String },
    #[error("displacement of landmark {name} is not finite")]
    NonFinite { name: String },
    #[error(
        "landmark {name} would move {distance_m:.3} m, more than the head's size ({limit_m:.3} m)"
    )]
    TooFar {
        name: String,
        distance_m: f64,
        limit_m: f64,
    },
    #[error("landmarks {a} and {b} would land on the same point")]
    DuplicateTargets { a: String, b: String },
    #[error("interpolation failed: {0}")]
    Rbf(#[from] RbfError),
}

/// The result of a deformation.
#[derive(Debug, Clone, PartialEq)]
pub struct Deformation {
    /// New positions, one per template position (render vertices follow their position).
    pub positions: Vec<Point3<f64>>,
    /// Per landmark of the scheme: distance (metres) between where it landed and its target.
    pub residuals: Vec<f64>,
    /// The nested thinning levels used (`regionwise`, `multilevel`); indices into the
    /// scheme's landmarks, coarsest first.
    pub levels: Option<Levels>,
}

/// Soft region weights over the template (SPEC §4.1): a partition of unity per position,
/// from geodesic distances to each region. Compute once per template and reuse.
#[derive(Debug, Clone, PartialEq)]
pub struct RegionWeights {
    /// Geodesic distance (metres) from each position to each region, `[region][position]`;
    /// infinite where the region is not reachable on the skin.
    distance: Vec<Vec<f64>>,
    /// Whether a position is on the skin graph (others take their own region's weight).
    on_skin: Vec<bool>,
    face_width: f64,
}

impl RegionWeights {
    /// Geodesic distances over the template's skin (one multi-source Dijkstra per region).
    pub fn compute(template: &Template) -> Self {
        let mesh = &template.mesh;
        let skin_triangle = |t: usize| {
            mesh.part_of_triangle(t)
                .is_some_and(|i| template.part_kinds[i] == PartKind::Skin)
        };
        let graph = EdgeGraph::new(mesh, skin_triangle);
        let mut on_skin = vec![false; mesh.positions.len()];
        for t in (0..mesh.triangles.len()).filter(|&t| skin_triangle(t)) {
            for v in mesh.triangles[t] {
                on_skin[mesh.vertex_position[v as usize] as usize] = true;
            }
        }
        let distance = Region::ALL
            .iter()
            .map(|&r| {
                let seeds: Vec<u32> = (0..mesh.positions.len())
                    .filter(|&p| on_skin[p] && template.regions[p] == r)
                    .map(|p| p as u32)
                    .collect();
                graph
                    .nearest_seed(&seeds)
                    .into_iter()
                    .map(|(d, _)| d)
                    .collect()
            })
            .collect();
        let face_width = face_width(template);
        Self {
            distance,
            on_skin,
            face_width,
        }
    }

    /// Weights `w[region]` at position `p` for band `b` (metres): the face regions'
    /// weights are ψ(g_r/b) normalised to sum 1, then faded to zero toward `Rest` by
    /// 1 − ψ(g_rest/b_rest), so `Rest` (which carries no data) never moves and the face
    /// meets it continuously. Off the skin, a position belongs wholly to its own region.
    fn at(&self, template: &Template, p: usize, b: f64, b_rest: f64) -> [f64; 9] {
        let mut w = [0.0; 9];
        let own = template.regions[p].id() as usize;
        if !self.on_skin[p] {
            if own != 0 {
                w[own] = 1.0;
            }
            return w;
        }
        if own == 0 {
            return w;
        }
        for (r, weight) in w.iter_mut().enumerate().skip(1) {
            *weight = wendland(self.distance[r][p] / b);
        }
        let sum: f64 = w.iter().sum();
        let fade = 1.0 - wendland(self.distance[0][p] / b_rest);
        w.iter_mut().for_each(|x| *x *= fade / sum);
        w
    }
}

/// ψ(t) = (1 − t)⁴₊ (4t + 1): 1 at 0, 0 from 1 on, C².
fn wendland(t: f64) -> f64 {
    if !(0.0..1.0).contains(&t) {
        return if t < 0.0 { 1.0 } else { 0.0 };
    }
    (1.0 - t).powi(4) * (4.0 * t + 1.0)
}

/// Distance between the two tragi (or the x-extent of the skin when the template does
/// not know them), metres.
fn face_width(template: &Template) -> f64 {
    if let Some(points) = template.landmark_positions("facefit48") {
        let get = |n: &str| points.iter().find(|(m, _)| *m == n).map(|(_, p)| *p);
        if let (Some(a), Some(b)) = (get("tragus_l"), get("tragus_r")) {
            return (a - b).norm();
        }
    }
    template
        .mesh
        .bounds()
        .map_or(0.15, |(lo, hi)| (hi.x - lo.x).max(1e-3))
}

/// Deforms `template` so that each named landmark of `scheme` moves by its displacement
/// (metres, template space) and every other landmark of the scheme stays put. Returns
/// new positions for every template position, and per-landmark residuals.
pub fn deform(
    template: &Template,
    weights: &RegionWeights,
    scheme: &str,
    displacements: &[(&str, Vector3<f64>)],
    config: &DeformConfig,
) -> Result<Deformation, DeformError> {
    let binding = template
        .scheme(scheme)
        .ok_or_else(|| DeformError::UnknownScheme(scheme.to_string()))?;
    let (centres, values) = landmark_data(template, binding, displacements)?;
    let regions: Vec<u8> = binding
        .scheme
        .landmarks
        .iter()
        .map(|l| l.region.id())
        .collect();
    // Mirror pairs leave the levels together, so symmetric edits stay symmetric.
    let mirror: Vec<Option<usize>> = binding.scheme.landmarks.iter().map(|l| l.mirror).collect();
    let positions = &template.mesh.positions;

    let (field, levels) = match config.method {
        Method::Global => {
            let (lo, hi) = template
                .mesh
                .bounds()
                .unwrap_or((Point3::origin(), Point3::origin()));
            let kernel = Kernel::Exponential {
                scale: config.pighin_scale * (hi.y - lo.y).max(1e-3),
            };
            let f = pighin::fit(&centres, &values, kernel, Polynomial::Affine)?;
            (f.eval_many(positions), None)
        }
        Method::Multilevel => {
            let levels = thin_mirrored(&centres, &regions, &mirror, &config.thinning)?;
            let f = fit_multilevel(&centres, &values, &levels, &config.multilevel)?;
            (f.eval_many(positions), Some(levels))
        }
        Method::Regionwise => {
            let levels = thin_mirrored(&centres, &regions, &mirror, &config.thinning)?;
            let field = regionwise(
                template, weights, binding, &centres, &values, &levels, config,
            )?;
            (field, Some(levels))
        }
    };

    let mut out: Vec<Point3<f64>> = positions.iter().zip(&field).map(|(p, d)| p + d).collect();
    move_rigid_parts(template, &field, &mut out);
    let residuals = centres
        .iter()
        .zip(&values)
        .zip(&binding.bindings)
        .map(|((c, d), b)| (point_on(template, b.point, &out) - (c + d)).norm())
        .collect();
    Ok(Deformation {
        positions: out,
        residuals,
        levels,
    })
}

/// A surface point evaluated on new positions of the template's mesh.
fn point_on(template: &Template, point: SurfacePoint, positions: &[Point3<f64>]) -> Point3<f64> {
    let mesh = &template.mesh;
    match point {
        SurfacePoint::Vertex(p) => positions[p as usize],
        SurfacePoint::Barycentric { triangle, weights } => {
            let tri = mesh.triangles[triangle as usize];
            let sum = tri
                .iter()
                .zip(weights)
                .map(|(&v, w)| {
                    positions[mesh.vertex_position[v as usize] as usize].coords * f64::from(w)
                })
                .sum::<Vector3<f64>>();
            Point3::from(sum)
        }
    }
}

/// Landmark positions (centres) and their displacements, in scheme order.
type LandmarkData = (Vec<Point3<f64>>, Vec<Vector3<f64>>);

/// Landmark positions and displacement vectors for every landmark of the scheme
/// (unnamed landmarks get zero), after validating the named ones.
fn landmark_data(
    template: &Template,
    binding: &SchemeBinding,
    displacements: &[(&str, Vector3<f64>)],
) -> Result<LandmarkData, DeformError> {
    let scheme = &binding.scheme;
    let centres: Vec<Point3<f64>> = binding
        .bindings
        .iter()
        .map(|b| template.surface_point(b.point))
        .collect();
    let mut values = vec![Vector3::zeros(); centres.len()];
    let size = template
        .mesh
        .bounds()
        .map_or(1.0, |(lo, hi)| (hi - lo).norm());
    for &(name, d) in displacements {
        let i = scheme
            .index_of(name)
            .ok_or_else(|| DeformError::UnknownLandmark {
                scheme: scheme.name.to_string(),
                name: name.to_string(),
            })?;
        if !d.iter().all(|c| c.is_finite()) {
            return Err(DeformError::NonFinite {
                name: name.to_string(),
            });
        }
        if d.norm() > size {
            return Err(DeformError::TooFar {
                name: name.to_string(),
                distance_m: d.norm(),
                limit_m: size,
            });
        }
        values[i] = d;
    }
    // Two landmarks landing (nearly) on one point would fold the surface between them.
    let targets: Vec<Point3<f64>> = centres.iter().zip(&values).map(|(c, d)| c + d).collect();
    let mut cells: HashMap<[i64; 3], usize> = HashMap::new();
    let cell = 1e-4;
    for (i, t) in targets.iter().enumerate() {
        let key = [t.x, t.y, t.z].map(|c| (c / cell).floor() as i64);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(&j) = cells.get(&[key[0] + dx, key[1] + dy, key[2] + dz])
                        && (targets[j] - t).norm() < cell
                    {
                        return Err(DeformError::DuplicateTargets {
                            a: scheme.landmarks[j].name.clone(),
                            b: scheme.landmarks[i].name.clone(),
                        });
                    }
                }
            }
        }
        cells.insert(key, i);
    }
    Ok((centres, values))
}

/// SPEC §4.2: d(v) = Σ_r w_r(v) s_r(v), s_r a multilevel CSRBF over the landmarks inside
/// region r's band, `Rest` carrying no data. Exact at every landmark because each s_r
/// interpolates all landmarks where w_r > 0 and the weights sum to 1.
fn regionwise(
    template: &Template,
    weights: &RegionWeights,
    binding: &SchemeBinding,
    centres: &[Point3<f64>],
    values: &[Vector3<f64>],
    levels: &Levels,
    config: &DeformConfig,
) -> Result<Vec<Vector3<f64>>, DeformError> {
    let positions = &template.mesh.positions;
    let b = config.band * weights.face_width;
    let landmark_position: Vec<Option<usize>> = binding
        .bindings
        .iter()
        .map(|bd| match bd.point {
            SurfacePoint::Vertex(p) => Some(p as usize),
            _ => None,
        })
        .collect();
    // Rest's band ends before the nearest landmark, so w_rest = 0 at every landmark.
    let min_rest = landmark_position
        .iter()
        .flatten()
        .map(|&p| weights.distance[0][p])
        .fold(f64::INFINITY, f64::min);
    let b_rest = b.min(0.99 * min_rest).max(1e-6);

    let w: Vec<[f64; 9]> = (0..positions.len())
        .map(|p| weights.at(template, p, b, b_rest))
        .collect();
    let landmark_weight = |i: usize, r: usize| -> f64 {
        match landmark_position[i] {
            Some(p) => w[p][r],
            None => (binding.scheme.landmarks[i].region.id() as usize == r) as u8 as f64,
        }
    };

    let mut field = vec![Vector3::zeros(); positions.len()];
    #[allow(clippy::needless_range_loop)] // r is a region id, used across several tables
    for r in 1..9 {
        let members: Vec<usize> = (0..centres.len())
            .filter(|&i| landmark_weight(i, r) > 0.0)
            .collect();
        let affected: Vec<usize> = (0..positions.len()).filter(|&p| w[p][r] > 0.0).collect();
        if members.is_empty() || affected.is_empty() {
            continue;
        }
        let local_centres: Vec<Point3<f64>> = members.iter().map(|&i| centres[i]).collect();
        let local_values: Vec<Vector3<f64>> = members.iter().map(|&i| values[i]).collect();
        if local_values.iter().all(|v| *v == Vector3::zeros()) {
            continue;
        }
        let local_levels = restrict_levels(levels, &members);
        // Pure CSRBF (no level-0 affine) with bounded supports, so each region's
        // interpolant fades out near the region instead of extrapolating.
        let local = MultilevelConfig {
            level0_affine: false,
            max_support: Some(config.region_support * weights.face_width),
            ..config.multilevel
        };
        let s = fit_multilevel(&local_centres, &local_values, &local_levels, &local)?;
        let points: Vec<Point3<f64>> = affected.iter().map(|&p| positions[p]).collect();
        for (&p, d) in affected.iter().zip(s.eval_many(&points)) {
            field[p] += w[p][r] * d;
        }
    }
    Ok(field)
}

/// The levels of `levels` restricted to `members` (renumbered to positions in
/// `members`), dropping empty levels.
fn restrict_levels(levels: &Levels, members: &[usize]) -> Levels {
    let index: HashMap<usize, usize> = members.iter().enumerate().map(|(k, &i)| (i, k)).collect();
    let mut out: Vec<Vec<usize>> = levels
        .levels
        .iter()
        .map(|level| {
            level
                .iter()
                .filter_map(|i| index.get(i).copied())
                .collect::<Vec<_>>()
        })
        .filter(|l: &Vec<usize>| !l.is_empty())
        .collect();
    out.dedup();
    if out.last().map(Vec::len) != Some(members.len()) {
        out.push((0..members.len()).collect());
    }
    Levels { levels: out }
}

/// Rigid parts (eyeballs, teeth) translate as one body per (part kind, region) by the
/// field at their centroid, so they neither stretch nor shear (SPEC §4.4).
fn move_rigid_parts(template: &Template, field: &[Vector3<f64>], out: &mut [Point3<f64>]) {
    let mesh = &template.mesh;
    let mut bodies: HashMap<(u8, u8), Vec<usize>> = HashMap::new();
    for (part, kind) in mesh.parts.iter().zip(&template.part_kinds) {
        if !kind.is_rigid() {
            continue;
        }
        for t in part.triangles.clone() {
            for v in mesh.triangles[t] {
                let p = mesh.vertex_position[v as usize] as usize;
                bodies
                    .entry((*kind as u8, template.regions[p].id()))
                    .or_default()
                    .push(p);
            }
        }
    }
    for mut body in bodies.into_values() {
        body.sort_unstable();
        body.dedup();
        let n = body.len() as f64;
        let shift = body.iter().map(|&p| field[p]).sum::<Vector3<f64>>() / n;
        for p in body {
            out[p] = mesh.positions[p] + shift;
        }
    }
}
