//! Head templates: a generic head mesh with its landmark bindings, functional regions and
//! (optionally) blendshapes — the "generic model" the paper deforms into a specific head.
//!
//! The default template is built from ICT FaceKit (MIT) by [`ict::build_template`] and embedded in
//! the crate in facefit's packed form ([`pack`]); [`default_template`] decodes it without
//! touching the file system or the network.

pub mod ict;
pub mod pack;
pub mod shapes;

use nalgebra::{Point3, Vector3};

use crate::landmarks::{LandmarkScheme, ViewSet};
use crate::mesh::Mesh;
use crate::regions::Region;

pub use pack::PackError;
pub use shapes::{ShapeLibrary, ShapeSet};

/// What a part of the template is, which decides how deformation treats it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PartKind {
    /// Skin surface that takes the photo texture and deforms elastically.
    Skin = 0,
    /// An eyeball: moves rigidly with its eye region.
    Eye = 1,
    /// Teeth: move rigidly with their jaw.
    Teeth = 2,
    /// Gums, tongue and other mouth interior surfaces.
    MouthInterior = 3,
}

impl PartKind {
    pub fn from_id(id: u8) -> Option<PartKind> {
        [
            PartKind::Skin,
            PartKind::Eye,
            PartKind::Teeth,
            PartKind::MouthInterior,
        ]
        .get(usize::from(id))
        .copied()
    }

    pub fn name(self) -> &'static str {
        match self {
            PartKind::Skin => "skin",
            PartKind::Eye => "eye",
            PartKind::Teeth => "teeth",
            PartKind::MouthInterior => "mouth_interior",
        }
    }

    /// Whether the part moves as a rigid body rather than elastically.
    pub fn is_rigid(self) -> bool {
        matches!(self, PartKind::Eye | PartKind::Teeth)
    }
}

/// Where a landmark sits on the template surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SurfacePoint {
    /// Exactly at a position of the mesh.
    Vertex(u32),
    /// Inside a triangle (render-vertex indices of `Mesh::triangles[triangle]`), with
    /// barycentric weights summing to 1.
    Barycentric { triangle: u32, weights: [f32; 3] },
}

/// One landmark's binding to the template.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Binding {
    pub point: SurfacePoint,
    /// Views in which the landmark is normally visible on this template (derived from
    /// its geometry: facing the camera and not occluded).
    pub views: ViewSet,
}

/// A landmark scheme bound to a template: `bindings[i]` is `scheme.landmarks[i]`.
#[derive(Debug, Clone, PartialEq)]
pub struct SchemeBinding {
    pub scheme: LandmarkScheme,
    pub bindings: Vec<Binding>,
}

/// A generic head. Positions are metres, right-handed, Y-up, the face looking along +Z.
#[derive(Debug, Clone, PartialEq)]
pub struct Template {
    pub name: String,
    pub description: String,
    pub mesh: Mesh,
    /// Kind of each `mesh.parts[i]`.
    pub part_kinds: Vec<PartKind>,
    /// Functional region of each position.
    pub regions: Vec<Region>,
    /// The landmark schemes this template knows.
    pub schemes: Vec<SchemeBinding>,
}

impl Template {
    /// The binding of scheme `name`, if the template knows it.
    pub fn scheme(&self, name: &str) -> Option<&SchemeBinding> {
        self.schemes.iter().find(|s| s.scheme.name == name)
    }

    /// The 3D position of a surface point on the current mesh.
    pub fn surface_point(&self, point: SurfacePoint) -> Point3<f64> {
        self.surface_point_on(point, &self.mesh.positions)
    }

    /// The 3D position of a surface point on other positions of the same mesh (one per
    /// template position, e.g. a deformed head).
    pub fn surface_point_on(&self, point: SurfacePoint, positions: &[Point3<f64>]) -> Point3<f64> {
        match point {
            SurfacePoint::Vertex(p) => positions[p as usize],
            SurfacePoint::Barycentric { triangle, weights } => {
                let tri = self.mesh.triangles[triangle as usize];
                let mut acc = Vector3::zeros();
                for (&v, w) in tri.iter().zip(weights) {
                    let p = self.mesh.vertex_position[v as usize] as usize;
                    acc += positions[p].coords * f64::from(w);
                }
                Point3::from(acc)
            }
        }
    }

    /// Every landmark of scheme `name` with its 3D position (metres), in scheme order.
    pub fn landmark_positions(&self, name: &str) -> Option<Vec<(&str, Point3<f64>)>> {
        let s = self.scheme(name)?;
        Some(
            s.scheme
                .landmarks
                .iter()
                .zip(&s.bindings)
                .map(|(l, b)| (l.name.as_str(), self.surface_point(b.point)))
                .collect(),
        )
    }

    /// Region id per position, as written to the `_REGION` glTF attribute.
    pub fn region_ids(&self) -> Vec<u8> {
        self.regions.iter().map(|r| r.id()).collect()
    }
}

/// The packed default template (ICT FaceKit head), generated by `facefit template
/// build-ict`; see `assets/README.md`.
pub const DEFAULT_TEMPLATE_BYTES: &[u8] = include_bytes!("../../assets/ict-head.fftemplate");

/// The packed ICT FaceKit expression (53) and identity (100) shapes.
pub const DEFAULT_SHAPES_BYTES: &[u8] = include_bytes!("../../assets/ict-shapes.ffshapes");

/// Name under which the default template is published.
pub const DEFAULT_TEMPLATE_NAME: &str = "default";

/// Decodes the built-in template. No I/O; a few milliseconds in release builds.
pub fn default_template() -> Result<Template, PackError> {
    pack::decode_template(DEFAULT_TEMPLATE_BYTES)
}

/// The built-in template's blendshapes, decoded lazily shape by shape.
pub fn default_shapes(template: &Template) -> Result<ShapeLibrary<'static>, PackError> {
    ShapeLibrary::parse(DEFAULT_SHAPES_BYTES, template.mesh.positions.len())
}
