//! Fuzzes the glTF importer (`.glb` and `.gltf`): any input must import or fail with an
//! error, never panic, and what imports must be a valid mesh.
#![no_main]

use facefit_core::ImportLimits;
use facefit_core::gltf::import_gltf;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(imported) = import_gltf(data, &ImportLimits::default()) {
        imported
            .mesh
            .validate()
            .expect("imported glTF mesh is valid");
    }
});
