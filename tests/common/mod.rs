//! Helpers shared by the black-box tests.

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs the Khronos glTF-Validator on `file` and requires 0 errors and 0 warnings.
/// Without `npm ci --prefix tools/validate-gltf` it is skipped, except in CI.
pub fn validate_glb(file: &Path) {
    let tool = root().join("tools/validate-gltf");
    if !tool.join("node_modules/gltf-validator").exists() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must run the validator: npm ci --prefix tools/validate-gltf"
        );
        eprintln!("skipping glTF-Validator: run `npm ci --prefix tools/validate-gltf`");
        return;
    }
    let out = Command::new("node")
        .arg(tool.join("validate.mjs"))
        .arg(file)
        .output()
        .expect("node runs");
    let report = String::from_utf8_lossy(&out.stdout);
    eprintln!("{report}");
    assert!(out.status.success(), "glTF-Validator: {report}");
    assert!(report.contains("errors=0 warnings=0"), "{report}");
}

/// Every file under `dir`, as paths relative to it, sorted (none if it does not exist).
pub fn files_under(dir: &Path) -> Vec<String> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(root, &p, out);
                } else {
                    out.push(p.strip_prefix(root).unwrap().display().to_string());
                }
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}
