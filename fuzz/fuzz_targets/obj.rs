//! Fuzzes the OBJ importer, and the MTL parser by offering the input as its own material
//! library: any input must import or fail with an error, never panic, and what imports
//! must be a valid mesh.
#![no_main]

use facefit_core::ImportLimits;
use facefit_core::obj::{import_obj, import_obj_with_mtl};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = ImportLimits::default();
    let results = [
        import_obj(data, &limits),
        import_obj_with_mtl(data, Some(data), &limits),
    ];
    for imported in results.into_iter().flatten() {
        imported
            .mesh
            .validate()
            .expect("imported OBJ mesh is valid");
    }
});
