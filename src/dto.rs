//! Wire types: the JSON shapes `facefit` prints. They are contracts for the programs
//! that read them, converted by hand from core types so the core stays serde-free.

use facefit_core::landmarks::LandmarkScheme;
use facefit_core::mesh::{Imported, SourceObject};
use facefit_core::template::Template;
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// `facefit inspect FILE`: one entry per mesh object of the file.
#[derive(Debug, Serialize)]
pub struct Inspect {
    pub format: &'static str,
    pub objects: Vec<InspectObject>,
    /// Recoverable oddities the importer noticed.
    pub warnings: Vec<String>,
}

#[derive(Debug, Serialize)]
pub struct InspectObject {
    pub name: String,
    pub vertices: usize,
    pub triangles: usize,
    pub uvs: usize,
    pub normals: bool,
    pub material: Option<String>,
}

impl Inspect {
    pub fn new(format: &'static str, imported: &Imported) -> Self {
        Self {
            format,
            objects: imported.objects.iter().map(InspectObject::from).collect(),
            warnings: imported.warnings.clone(),
        }
    }
}

impl From<&SourceObject> for InspectObject {
    fn from(o: &SourceObject) -> Self {
        Self {
            name: o.name.clone(),
            vertices: o.vertices,
            triangles: o.triangles,
            uvs: o.uvs,
            normals: o.normals,
            material: o.material.clone(),
        }
    }
}

/// `facefit landmarks NAME`: a landmark scheme, with each landmark's position and
/// normally visible views on the default template.
#[derive(Debug, Serialize)]
pub struct Scheme {
    pub name: &'static str,
    pub description: &'static str,
    pub template: String,
    pub landmarks: Vec<Landmark>,
}

#[derive(Debug, Serialize)]
pub struct Landmark {
    pub name: String,
    pub description: String,
    pub region: &'static str,
    pub region_id: u8,
    pub mirror: Option<String>,
    /// A silhouette (contour) point rather than a fixed surface point.
    pub silhouette: bool,
    /// Views in which the landmark is normally visible.
    pub views: Vec<&'static str>,
    /// Position on the template, metres, Y-up, face toward +Z.
    pub template_position: [f64; 3],
}

impl Scheme {
    pub fn new(scheme: &LandmarkScheme, template: &Template) -> Self {
        let bound = template.scheme(scheme.name);
        let landmarks = scheme
            .landmarks
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let binding = bound.map(|b| b.bindings[i]);
                let p = binding.map(|b| template.surface_point(b.point));
                Landmark {
                    name: l.name.clone(),
                    description: l.description.clone(),
                    region: l.region.name(),
                    region_id: l.region.id(),
                    mirror: l.mirror.map(|m| scheme.landmarks[m].name.clone()),
                    silhouette: l.silhouette,
                    views: binding
                        .map_or_else(Vec::new, |b| b.views.iter().map(|v| v.name()).collect()),
                    template_position: p.map_or([f64::NAN; 3], |p| [p.x, p.y, p.z]),
                }
            })
            .collect();
        Self {
            name: scheme.name,
            description: scheme.description,
            template: template.name.clone(),
            landmarks,
        }
    }
}

/// `facefit deform EDIT.json`: an elastic edit of a template. Unknown fields are errors.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Edit {
    pub template: String,
    pub scheme: String,
    /// `regionwise` (default), `multilevel` or `global`.
    #[serde(default = "default_method")]
    pub method: String,
    /// Landmark name → displacement `[dx, dy, dz]`, metres, template space.
    pub displacements: BTreeMap<String, [f64; 3]>,
}

fn default_method() -> String {
    "regionwise".to_string()
}

/// `facefit fit REQUEST.json` and `POST /v1/fits`: the fit request document
/// (`api/openapi.yaml#/components/schemas/FitRequest`). Unknown fields are errors.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitRequest {
    #[serde(default = "default_template")]
    pub template: String,
    /// `ibug68` or `facefit48`.
    pub scheme: String,
    pub views: Vec<FitView>,
    #[serde(default)]
    pub options: FitOptions,
    /// Free-form client data, returned as given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metadata: Option<serde_json::Map<String, serde_json::Value>>,
    /// Where `POST /v1/fits` announces the job's end (ignored by `facefit fit`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub webhook: Option<Webhook>,
}

/// A webhook: a URL that receives a signed POST (Standard Webhooks) when the job ends.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Webhook {
    /// `https://…` (or `http://…`).
    pub url: String,
    /// The signing secret, `whsec_` + base64 of 24–64 random bytes.
    pub secret: String,
}

/// One photo of a fit request.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitView {
    /// `front`, `left_45`, `right_45`, `left_profile` or `right_profile`.
    pub name: String,
    /// The photo: a path relative to the request file (CLI) or a multipart part name (API).
    pub photo: String,
    /// Landmark name → `[x, y]`, image pixels after EXIF orientation; only those shown.
    pub landmarks: BTreeMap<String, [f64; 2]>,
    /// Focal length in pixels, if the client knows it (overrides EXIF).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focal_px: Option<f64>,
    /// The camera's yaw in degrees (positive towards the subject's left), if known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw_deg: Option<f64>,
}

/// Fit options; every one has a default.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitOptions {
    /// `regionwise`, `multilevel` or `global`.
    pub method: String,
    /// Texture width and height, a power of two in 512–4096.
    pub texture_size: u32,
    /// `png` or `jpeg`.
    pub texture_format: String,
    /// `template` (the template's UVs) or `cylindrical`.
    pub uv_mode: String,
    /// The six muscle expressions as morph targets.
    pub expressions: bool,
    /// The transferred blendshapes as morph targets.
    pub blendshapes: bool,
    /// Blendshape names: `template` (ICT, `mouthSmile_L`) or `arkit` (`mouthSmileLeft`).
    pub blendshape_names: String,
    /// The animation clip cycling the six expressions.
    pub animation: bool,
    /// The preview images (each photo with the fitted mesh over it, two renders).
    pub previews: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            method: "regionwise".into(),
            texture_size: 2048,
            texture_format: "png".into(),
            uv_mode: "template".into(),
            expressions: true,
            blendshapes: true,
            blendshape_names: "template".into(),
            animation: true,
            previews: true,
        }
    }
}

fn default_template() -> String {
    "default".to_string()
}

/// `report.json` of a fit: what was solved, how well, and how long it took.
#[derive(Debug, Serialize)]
pub struct FitReport {
    pub facefit_version: &'static str,
    pub template: String,
    pub scheme: String,
    /// Per used view: the camera in OpenCV axes (x right, y down, z forward), world →
    /// camera `x_c = R X + t` with X in the GLB's frame (metres).
    pub cameras: Vec<ReportCamera>,
    /// Per used view: reprojection error of each landmark used, pixels.
    pub residuals_px: BTreeMap<String, BTreeMap<String, f64>>,
    /// Landmarks dropped as outliers.
    pub outliers: Vec<ReportOutlier>,
    /// Views and inputs that were doubtful, dropped or rejected (human-readable).
    pub warnings: Vec<String>,
    /// The reconstructed 3D landmarks, metres, GLB frame.
    pub landmarks_3d: BTreeMap<String, [f64; 3]>,
    pub deformation: ReportDeformation,
    pub texture: ReportTexture,
    /// The morph targets of the GLB, in order.
    pub morph_targets: Vec<String>,
    /// Seconds per stage (`decode`, `cameras`, `deformation`, `texture`, `expressions`,
    /// `glb`, `total`).
    pub timings_s: BTreeMap<String, f64>,
    /// Peak resident memory of the process, bytes (Linux; absent elsewhere).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_memory_bytes: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metadata: Option<serde_json::Map<String, serde_json::Value>>,
}

#[derive(Debug, Serialize)]
pub struct ReportCamera {
    pub view: String,
    pub focal_px: f64,
    /// 3×3 row-major.
    pub rotation: [f64; 9],
    pub translation: [f64; 3],
    pub reprojection_rms_px: f64,
}

#[derive(Debug, Serialize)]
pub struct ReportOutlier {
    pub view: String,
    pub landmark: String,
    pub error_px: f64,
}

#[derive(Debug, Serialize)]
pub struct ReportDeformation {
    pub method: &'static str,
    /// The thinning levels (landmark names, coarsest first), for the hierarchical methods.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub levels: Option<Vec<Vec<String>>>,
    /// Largest distance between a deformed landmark and its target, metres.
    pub max_residual_m: f64,
}

#[derive(Debug, Serialize)]
pub struct ReportTexture {
    pub size: u32,
    pub format: String,
    pub uv_mode: String,
    /// Per view: its share of the blend over the seen texels (the shares sum to 1).
    pub view_share: BTreeMap<String, f64>,
    /// Share of the island texels no photo sees, filled from their surroundings.
    pub filled_share: f64,
    pub warnings: Vec<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The property names of `schema` in api/openapi.yaml, with their `default:` values
    /// (the file is written with two-space indentation: schemas at 4, properties at 8).
    fn schema_properties(schema: &str) -> BTreeMap<String, Option<String>> {
        let yaml = include_str!("../api/openapi.yaml");
        let mut lines = yaml.lines().skip_while(|l| *l != format!("    {schema}:"));
        lines.next().expect("schema present");
        let mut out = BTreeMap::new();
        let mut current: Option<String> = None;
        for line in lines.take_while(|l| l.is_empty() || l.starts_with("     ")) {
            let property = line
                .strip_prefix("        ")
                .and_then(|l| l.strip_suffix(':'))
                .filter(|name| !name.starts_with(' '));
            if let Some(name) = property {
                current = Some(name.to_string());
                out.insert(name.to_string(), None);
            } else if let (Some(name), Some(value), true) = (
                &current,
                line.trim_start().strip_prefix("default: "),
                line.starts_with("          d"),
            ) {
                out.insert(name.clone(), Some(value.to_string()));
            }
        }
        out
    }

    #[test]
    fn the_fit_request_types_match_the_openapi_schema() {
        let options = serde_json::to_value(FitOptions::default()).unwrap();
        let documented = schema_properties("FitOptions");
        let keys: Vec<&String> = options.as_object().unwrap().keys().collect();
        assert_eq!(keys, documented.keys().collect::<Vec<_>>());
        for (name, value) in options.as_object().unwrap() {
            let default = documented[name]
                .as_deref()
                .expect("every option has a default");
            let shown = match value {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            assert_eq!(shown, default, "options.{name}");
        }
        let request: FitRequest = serde_json::from_str(
            r#"{"scheme": "ibug68", "metadata": {"a": 1},
                "webhook": {"url": "https://example.com/h", "secret": "whsec_AAAA"},
                "views": [{"name": "front", "photo": "f.jpg", "landmarks": {}, "focal_px": 1.0, "yaw_deg": 0.0}]}"#,
        )
        .unwrap();
        let request = serde_json::to_value(request).unwrap();
        let keys = |v: &serde_json::Value| -> Vec<String> {
            v.as_object().unwrap().keys().cloned().collect()
        };
        assert_eq!(
            keys(&request),
            schema_properties("FitRequest")
                .into_keys()
                .collect::<Vec<_>>()
        );
        assert_eq!(
            keys(&request["views"][0]),
            schema_properties("FitView").into_keys().collect::<Vec<_>>()
        );
    }
}
