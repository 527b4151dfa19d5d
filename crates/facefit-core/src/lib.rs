//! facefit-core: the pure core of facefit — meshes and their formats (ASE, OBJ, glTF),
//! the head template with its landmark schemes and functional regions, and the fitting
//! algorithms.
//!
//! Architecture invariant: nothing in this crate does I/O or awaits. Importers take
//! bytes, exporters return bytes, and the shell (the `facefit` binary) owns files,
//! JSON wire types and HTTP.

pub mod ase;
pub mod camera;
pub mod deform;
pub mod error;
pub mod expressions;
pub mod fit;
pub mod gltf;
pub mod landmarks;
pub mod mesh;
pub mod multiview;
pub mod obj;
pub mod photo;
pub mod raster;
pub mod rbf;
pub mod regions;
pub mod synth;
pub mod template;
pub mod texture;

pub use error::{ImportError, ImportErrorKind, ImportLimits, Location};
pub use mesh::{Imported, Material, Mesh, MeshError, MeshStats, MorphTarget, Part, SourceObject};
