//! The blob store of the embedded default: a directory tree under `DATA/blobs`.
//!
//! Layout: `jobs/{id}/photos/{n}.{ext}` (the metadata-stripped photos) and
//! `jobs/{id}/attempts/{n}/…` (what attempt n wrote; the job row names the one that was
//! published). Writes go to a temporary name and are renamed into place, so a reader
//! never sees half a file and a crash leaves at most a `.tmp` file that erasing the job
//! removes with the rest.

use std::io;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone)]
pub struct Blobs {
    root: PathBuf,
}

impl Blobs {
    pub fn open(root: &Path) -> io::Result<Blobs> {
        std::fs::create_dir_all(root.join("jobs"))?;
        Ok(Blobs {
            root: root.to_path_buf(),
        })
    }

    /// The directory of everything stored for a job.
    pub fn job_dir(&self, job: &str) -> PathBuf {
        debug_assert!(
            is_safe_name(job),
            "job ids are generated, never client paths"
        );
        self.root.join("jobs").join(job)
    }

    pub fn photos_dir(&self, job: &str) -> PathBuf {
        self.job_dir(job).join("photos")
    }

    pub fn attempt_dir(&self, job: &str, attempt: i64) -> PathBuf {
        self.job_dir(job).join("attempts").join(attempt.to_string())
    }

    /// Writes `bytes` at `path` atomically (temporary file, fsync, rename).
    pub fn put(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        use std::io::Write;
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        let tmp = path.with_extension("tmp");
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    }

    /// Erases a directory tree; one that is already gone is not an error.
    pub fn erase(&self, dir: &Path) -> io::Result<()> {
        match std::fs::remove_dir_all(dir) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }

    /// Erases every attempt directory of `job` except `keep`.
    pub fn erase_attempts_except(&self, job: &str, keep: Option<i64>) -> io::Result<()> {
        let dir = self.job_dir(job).join("attempts");
        let entries = match std::fs::read_dir(&dir) {
            Ok(e) => e,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(e),
        };
        for entry in entries {
            let entry = entry?;
            let name = entry.file_name();
            let n = name.to_str().and_then(|s| s.parse::<i64>().ok());
            if n.is_none() || n != keep {
                self.erase(&entry.path())?;
            }
        }
        Ok(())
    }

    /// Erases everything stored for `job`.
    pub fn erase_job(&self, job: &str) -> io::Result<()> {
        self.erase(&self.job_dir(job))
    }
}

impl Blobs {
    /// Job directories last modified before `before` (orphan candidates: a crash between
    /// storing photos and committing the row, or a worker that died after a DELETE).
    pub fn job_dirs_older_than(&self, before: std::time::SystemTime) -> io::Result<Vec<String>> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(self.root.join("jobs"))? {
            let entry = entry?;
            let modified = entry.metadata()?.modified()?;
            if let Some(name) = entry.file_name().to_str()
                && modified < before
                && is_safe_name(name)
            {
                out.push(name.to_string());
            }
        }
        Ok(out)
    }
}

/// Ids and file names facefit generates itself: `[A-Za-z0-9_.-]`, no leading dot.
pub fn is_safe_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
}
