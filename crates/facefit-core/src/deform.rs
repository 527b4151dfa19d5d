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

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::{Point3, Vector3};

use crate::rbf::multilevel::{MultilevelConfig, fit_multilevel};
use crate::rbf::thinning::{Levels, ThinningConfig, thin_mirrored};
use crate::rbf::{Kernel, Polynomial, RbfError, pighin};
use crate::regions::{EdgeGraph, Region};
use crate::template::{PackError, PartKind, SchemeBinding, SurfacePoint, Template};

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
    /// Width of the fade of the face's field into `Rest` (neck, scalp), as a fraction of
    /// face width (`regionwise`).
    pub rest_band: f64,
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
            rest_band: 0.25,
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
    #[error("region weights were computed for {weights} positions, the template has {positions}")]
    WeightsMismatch { weights: usize, positions: usize },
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

/// Everything about a template that a deformation can precompute (SPEC §4.1): geodesic
/// distances to each region, the rigid bodies, and — per landmark scheme and blending
/// band, on first use — the sparse soft-region-weight table. Compute once per template
/// and share it (it is `Sync`); [`default_prepared`] holds the built-in template's.
#[derive(Debug)]
pub struct RegionWeights {
    /// Geodesic distance (metres) from each position to each region, `[region][position]`;
    /// infinite where the region is not reachable on the skin.
    distance: Vec<Vec<f64>>,
    /// Whether a position is on the skin graph (others take their own region's weight).
    on_skin: Vec<bool>,
    /// Per position: geodesic distance to the nearest face (non-`Rest`) skin position
    /// and that position (`u32::MAX` if none is reachable).
    nearest_face: Vec<(f64, u32)>,
    face_width: f64,
    /// Positions of each rigid body (one per rigid part kind and region), sorted.
    rigid_bodies: Vec<Vec<u32>>,
    /// Length of the bounding-box diagonal and height of the template, metres.
    size: f64,
    height: f64,
    /// Blend tables already built, one per (scheme, band).
    blends: Mutex<Vec<Arc<Blend>>>,
    /// Thinning levels already built, one per (scheme, thinning parameters): they depend
    /// only on the template's landmark positions.
    levels: Mutex<Vec<(String, ThinningConfig, Arc<Levels>)>>,
}

/// The soft region weights of one (scheme, band): per face region, the positions where
/// its weight is positive, with the weights and the points gathered for evaluation.
#[derive(Debug)]
struct Blend {
    scheme: String,
    /// (band, rest band), fractions of face width.
    bands: (f64, f64),
    /// Indexed by region id; `Rest` (0) stays empty: it carries no data and never moves.
    regions: Vec<RegionBlend>,
    /// `w[region]` at each landmark of the scheme.
    landmark_weights: Vec<[f64; 9]>,
}

#[derive(Debug, Default)]
struct RegionBlend {
    positions: Vec<u32>,
    weights: Vec<f64>,
    points: Vec<Point3<f64>>,
}

impl RegionWeights {
    /// Geodesic distances over the template's skin (one multi-source Dijkstra per region)
    /// and the rigid bodies.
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
        let face_seeds: Vec<u32> = (0..mesh.positions.len())
            .filter(|&p| on_skin[p] && template.regions[p] != Region::Rest)
            .map(|p| p as u32)
            .collect();
        let nearest_face = graph
            .nearest_seed(&face_seeds)
            .into_iter()
            .map(|(d, s)| match s {
                u32::MAX => (d, u32::MAX),
                s => (d, face_seeds[s as usize]),
            })
            .collect();
        let bounds = mesh.bounds();
        Self {
            distance,
            on_skin,
            nearest_face,
            face_width: face_width(template),
            rigid_bodies: rigid_bodies(template),
            size: bounds.map_or(1.0, |(lo, hi)| (hi - lo).norm()),
            height: bounds.map_or(1e-3, |(lo, hi)| (hi.y - lo.y).max(1e-3)),
            blends: Mutex::new(Vec::new()),
            levels: Mutex::new(Vec::new()),
        }
    }

    /// Weights `w[region]` at position `p` for band `b` and rest band `b_rest` (metres).
    /// On the face, ψ(g_r/b) normalised to sum 1, so `Rest` has no weight anywhere on
    /// the face and every landmark is interpolated exactly. On `Rest` skin, the weights
    /// of the nearest face position faded by ψ(g_face/b_rest): the face's field carries
    /// on into the neck and scalp and dies out over `b_rest` instead of stopping at the
    /// border (a border pinned to zero folds the skin under a chin that moves).
    /// Off the skin, a position belongs wholly to its own region.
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
            let (g_face, nearest) = self.nearest_face[p];
            if nearest == u32::MAX || g_face >= b_rest {
                return w;
            }
            let fade = wendland(g_face / b_rest);
            let mut w = self.at(template, nearest as usize, b, b_rest);
            w.iter_mut().for_each(|x| *x *= fade);
            return w;
        }
        for (r, weight) in w.iter_mut().enumerate().skip(1) {
            *weight = wendland(self.distance[r][p] / b);
        }
        let sum: f64 = w.iter().sum();
        w.iter_mut().for_each(|x| *x /= sum);
        w
    }

    /// The soft weight of `region` at every template position, for `band` and `rest_band`
    /// as fractions of face width (the weights the region-wise deformation blends with):
    /// 1 deep inside the region, fading to 0 across its borders. `None` if these weights
    /// were computed for a template with another position count.
    pub fn region_weight(
        &self,
        template: &Template,
        region: Region,
        band: f64,
        rest_band: f64,
    ) -> Option<Vec<f64>> {
        if self.on_skin.len() != template.mesh.positions.len() {
            return None;
        }
        let b = band * self.face_width;
        let b_rest = (rest_band * self.face_width).max(1e-6);
        let r = region.id() as usize;
        Some(
            (0..self.on_skin.len())
                .map(|p| self.at(template, p, b, b_rest)[r])
                .collect(),
        )
    }

    /// The blend table of `binding`'s scheme for `band` (fraction of face width), built
    /// on first use and kept.
    fn blend(&self, template: &Template, binding: &SchemeBinding, bands: (f64, f64)) -> Arc<Blend> {
        let mut cache = self.blends.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(found) = cache
            .iter()
            .find(|b| b.bands == bands && b.scheme == binding.scheme.name)
        {
            return Arc::clone(found);
        }
        let built = Arc::new(self.build_blend(template, binding, bands));
        cache.push(Arc::clone(&built));
        built
    }

    /// The thinning levels of `binding`'s scheme (SPEC §3.4), built on first use and kept.
    fn levels(
        &self,
        binding: &SchemeBinding,
        centres: &[Point3<f64>],
        config: &ThinningConfig,
    ) -> Result<Arc<Levels>, RbfError> {
        let name = &binding.scheme.name;
        let mut cache = self.levels.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, _, found)) = cache.iter().find(|(s, c, _)| s == name && c == config) {
            return Ok(Arc::clone(found));
        }
        let landmarks = &binding.scheme.landmarks;
        let regions: Vec<u8> = landmarks.iter().map(|l| l.region.id()).collect();
        // Mirror pairs leave the levels together, so symmetric edits stay symmetric.
        let mirror: Vec<Option<usize>> = landmarks.iter().map(|l| l.mirror).collect();
        let built = Arc::new(thin_mirrored(centres, &regions, &mirror, config)?);
        cache.push((name.to_string(), config.clone(), Arc::clone(&built)));
        Ok(built)
    }

    fn build_blend(
        &self,
        template: &Template,
        binding: &SchemeBinding,
        (band, rest_band): (f64, f64),
    ) -> Blend {
        let positions = &template.mesh.positions;
        let b = band * self.face_width;
        let b_rest = (rest_band * self.face_width).max(1e-6);
        let landmark_position: Vec<Option<usize>> = binding
            .bindings
            .iter()
            .map(|bd| match bd.point {
                SurfacePoint::Vertex(p) => Some(p as usize),
                _ => None,
            })
            .collect();
        let mut regions: Vec<RegionBlend> = (0..9).map(|_| RegionBlend::default()).collect();
        for (p, &point) in positions.iter().enumerate() {
            let w = self.at(template, p, b, b_rest);
            for (r, &wr) in w.iter().enumerate().skip(1) {
                if wr > 0.0 {
                    let slot = &mut regions[r];
                    slot.positions.push(p as u32);
                    slot.weights.push(wr);
                    slot.points.push(point);
                }
            }
        }
        let landmark_weights = landmark_position
            .iter()
            .zip(&binding.scheme.landmarks)
            .map(|(&p, l)| match p {
                Some(p) => self.at(template, p, b, b_rest),
                None => {
                    let mut w = [0.0; 9];
                    w[l.region.id() as usize] = 1.0;
                    w
                }
            })
            .collect();
        Blend {
            scheme: binding.scheme.name.to_string(),
            bands: (band, rest_band),
            regions,
            landmark_weights,
        }
    }
}

/// The built-in template and its [`RegionWeights`], decoded and computed once per
/// process and shared by every caller.
pub fn default_prepared() -> Result<&'static (Template, RegionWeights), PackError> {
    static PREPARED: OnceLock<Result<(Template, RegionWeights), PackError>> = OnceLock::new();
    PREPARED
        .get_or_init(|| {
            let template = crate::template::default_template()?;
            let weights = RegionWeights::compute(&template);
            Ok((template, weights))
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// The rigid bodies of a template: the positions of each (rigid part kind, region).
fn rigid_bodies(template: &Template) -> Vec<Vec<u32>> {
    let mesh = &template.mesh;
    let mut bodies: BTreeMap<(u8, u8), Vec<u32>> = BTreeMap::new();
    for (part, kind) in mesh.parts.iter().zip(&template.part_kinds) {
        if !kind.is_rigid() {
            continue;
        }
        for t in part.triangles.clone() {
            for v in mesh.triangles[t] {
                let p = mesh.vertex_position[v as usize];
                bodies
                    .entry((*kind as u8, template.regions[p as usize].id()))
                    .or_default()
                    .push(p);
            }
        }
    }
    bodies
        .into_values()
        .map(|mut body| {
            body.sort_unstable();
            body.dedup();
            body
        })
        .collect()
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
    if weights.on_skin.len() != template.mesh.positions.len() {
        return Err(DeformError::WeightsMismatch {
            weights: weights.on_skin.len(),
            positions: template.mesh.positions.len(),
        });
    }
    let (centres, values) = landmark_data(template, weights.size, binding, displacements)?;
    let positions = &template.mesh.positions;

    let (field, levels) = match config.method {
        Method::Global => {
            let kernel = Kernel::Exponential {
                scale: config.pighin_scale * weights.height,
            };
            let f = pighin::fit(&centres, &values, kernel, Polynomial::Affine)?;
            (f.eval_many(positions), None)
        }
        Method::Multilevel => {
            let levels = weights.levels(binding, &centres, &config.thinning)?;
            let f = fit_multilevel(&centres, &values, &levels, &config.multilevel)?;
            (f.eval_many(positions), Some(Levels::clone(&levels)))
        }
        Method::Regionwise => {
            let levels = weights.levels(binding, &centres, &config.thinning)?;
            let blend = weights.blend(template, binding, (config.band, config.rest_band));
            let mut field = vec![Vector3::zeros(); positions.len()];
            regionwise(
                &blend,
                weights.face_width,
                &centres,
                &values,
                &levels,
                config,
                &mut field,
            )?;
            (field, Some(Levels::clone(&levels)))
        }
    };

    let mut out: Vec<Point3<f64>> = positions.iter().zip(&field).map(|(p, d)| p + d).collect();
    move_rigid_parts(template, &weights.rigid_bodies, &field, &mut out);
    let residuals = centres
        .iter()
        .zip(&values)
        .zip(&binding.bindings)
        .map(|((c, d), b)| (template.surface_point_on(b.point, &out) - (c + d)).norm())
        .collect();
    Ok(Deformation {
        positions: out,
        residuals,
        levels,
    })
}

/// Landmark positions (centres) and their displacements, in scheme order.
type LandmarkData = (Vec<Point3<f64>>, Vec<Vector3<f64>>);

/// Landmark positions and displacement vectors for every landmark of the scheme
/// (unnamed landmarks get zero), after validating the named ones.
fn landmark_data(
    template: &Template,
    size: f64,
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
    // Two landmarks landing (nearly) on one point would fold the surface between them,
    // unless they lie close together on the template already: ibug68 puts the inner lip
    // points of a closed mouth on one point (0.8 mm apart on the default template), and
    // closing them pinches nothing. Schemes have tens of landmarks: the pairwise test is
    // cheaper than any index.
    let targets: Vec<Point3<f64>> = centres.iter().zip(&values).map(|(c, d)| c + d).collect();
    const SAME_POINT: f64 = 1e-4;
    const CLOSE_ON_TEMPLATE: f64 = 2e-3;
    let folds = |i: usize, j: usize| {
        (targets[j] - targets[i]).norm() < SAME_POINT
            && (centres[j] - centres[i]).norm() >= CLOSE_ON_TEMPLATE
    };
    for i in 0..targets.len() {
        if let Some(j) = (0..i).find(|&j| folds(i, j)) {
            return Err(DeformError::DuplicateTargets {
                a: scheme.landmarks[j].name.clone(),
                b: scheme.landmarks[i].name.clone(),
            });
        }
    }
    Ok((centres, values))
}

/// SPEC §4.2: d(v) = Σ_r w_r(v) s_r(v), s_r a multilevel CSRBF over the landmarks inside
/// region r's band, `Rest` carrying no data. Exact at every landmark because each s_r
/// interpolates all landmarks where w_r > 0 and the weights sum to 1.
fn regionwise(
    blend: &Blend,
    face_width: f64,
    centres: &[Point3<f64>],
    values: &[Vector3<f64>],
    levels: &Levels,
    config: &DeformConfig,
    field: &mut [Vector3<f64>],
) -> Result<(), DeformError> {
    // Pure CSRBF (no level-0 affine) with bounded supports, so each region's
    // interpolant fades out near the region instead of extrapolating.
    let local = MultilevelConfig {
        level0_affine: false,
        max_support: Some(config.region_support * face_width),
        ..config.multilevel
    };
    let mut delta = Vec::new();
    for (r, slot) in blend.regions.iter().enumerate().skip(1) {
        let members: Vec<usize> = (0..centres.len())
            .filter(|&i| blend.landmark_weights[i][r] > 0.0)
            .collect();
        if members.is_empty()
            || slot.positions.is_empty()
            || members.iter().all(|&i| values[i] == Vector3::zeros())
        {
            continue;
        }
        let local_centres: Vec<Point3<f64>> = members.iter().map(|&i| centres[i]).collect();
        let local_values: Vec<Vector3<f64>> = members.iter().map(|&i| values[i]).collect();
        let local_levels = restrict_levels(levels, &members);
        let s = fit_multilevel(&local_centres, &local_values, &local_levels, &local)?;
        delta.clear();
        delta.resize(slot.points.len(), Vector3::zeros());
        s.add_to(&slot.points, &mut delta);

        for ((&p, &w), d) in slot.positions.iter().zip(&slot.weights).zip(&delta) {
            field[p as usize] += w * d;
        }
    }
    Ok(())
}

/// The levels of `levels` restricted to `members` (renumbered to positions in
/// `members`), dropping empty levels.
fn restrict_levels(levels: &Levels, members: &[usize]) -> Levels {
    let n = members.last().map_or(0, |&i| i + 1);
    let mut index = vec![usize::MAX; n];
    for (k, &i) in members.iter().enumerate() {
        index[i] = k;
    }
    let mut out: Vec<Vec<usize>> = levels
        .levels
        .iter()
        .map(|level| {
            level
                .iter()
                .filter(|&&i| i < n && index[i] != usize::MAX)
                .map(|&i| index[i])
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
/// mean field over the body, so they neither stretch nor shear (SPEC §4.4).
fn move_rigid_parts(
    template: &Template,
    bodies: &[Vec<u32>],
    field: &[Vector3<f64>],
    out: &mut [Point3<f64>],
) {
    for body in bodies {
        let n = body.len() as f64;
        let shift = body
            .iter()
            .map(|&p| field[p as usize])
            .sum::<Vector3<f64>>()
            / n;
        for &p in body {
            out[p as usize] = template.mesh.positions[p as usize] + shift;
        }
    }
}
