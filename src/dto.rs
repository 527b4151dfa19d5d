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
