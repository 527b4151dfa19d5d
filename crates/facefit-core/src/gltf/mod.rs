//! glTF 2.0: import of `.gltf`/`.glb` templates and export of facefit's heads as GLB.

mod export;
mod import;

pub use export::*;
pub use import::*;
