//! Fuzz target: the ASE importer must return `Ok` or `Err` — never panic, hang or
//! allocate without bound — on any bytes, with the default limits.
#![no_main]

use facefit_core::ImportLimits;
use facefit_core::ase::import_ase;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Err(e) = import_ase(data, &ImportLimits::default()) {
        assert!(!e.to_string().is_empty());
    }
});
