//! Typed import errors shared by every mesh importer (ASE, OBJ, glTF): each names the
//! position in the input and the cause, so a user can find and fix the fault.

use std::fmt;

/// Where in an input file a problem was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// 1-based line of a text format (ASE, OBJ).
    Line(usize),
    /// Byte offset into a binary format (GLB).
    Byte(usize),
    /// JSON path into a glTF document, e.g. `meshes[0].primitives[1].indices`.
    Path(String),
    /// The input as a whole (empty file, missing section).
    File,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(n) => write!(f, "line {n}"),
            Location::Byte(n) => write!(f, "byte {n}"),
            Location::Path(p) => write!(f, "{p}"),
            Location::File => write!(f, "file"),
        }
    }
}

/// The cause of an import failure.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImportErrorKind {
    #[error("unexpected end of input{}", expected_suffix(.expected))]
    Truncated { expected: Option<String> },
    #[error("not a {expected} file (bad magic or header)")]
    BadMagic { expected: &'static str },
    #[error("{what} index {index} is out of range (count {count})")]
    IndexOutOfRange {
        what: &'static str,
        index: i64,
        count: usize,
    },
    #[error("{what}: declared {declared}, found {found}")]
    CountMismatch {
        what: &'static str,
        declared: usize,
        found: usize,
    },
    #[error("{what} is not a finite number")]
    NonFinite { what: &'static str },
    #[error("input is not valid UTF-8 (or UTF-16 with a byte-order mark)")]
    NotUtf8,
    #[error("{what} of {value} exceeds the limit of {limit}")]
    TooLarge {
        what: &'static str,
        value: u64,
        limit: u64,
    },
    #[error("{0}")]
    Syntax(String),
    #[error("unsupported: {0}")]
    Unsupported(String),
    #[error("no mesh data found")]
    Empty,
}

fn expected_suffix(expected: &Option<String>) -> String {
    match expected {
        Some(e) => format!(" (expected {e})"),
        None => String::new(),
    }
}

/// An import failure: which format, where, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{format} {location}: {kind}")]
pub struct ImportError {
    pub format: &'static str,
    pub location: Location,
    pub kind: ImportErrorKind,
}

impl ImportError {
    pub fn new(format: &'static str, location: Location, kind: ImportErrorKind) -> Self {
        Self {
            format,
            location,
            kind,
        }
    }
}

/// Size limits every importer checks *before* allocating for a declared count.
///
/// Besides these absolute caps, text importers also refuse a declared count that the
/// remaining input could not possibly hold (a 10-byte file claiming 10^12 vertices).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImportLimits {
    /// Largest input accepted, in bytes.
    pub max_bytes: u64,
    /// Most geometric vertices (positions) in one file.
    pub max_vertices: u64,
    /// Most triangles in one file (after triangulating polygons).
    pub max_triangles: u64,
    /// Deepest `{ … }` nesting (ASE) or JSON nesting accepted.
    pub max_depth: usize,
}

impl Default for ImportLimits {
    fn default() -> Self {
        Self {
            max_bytes: 512 * 1024 * 1024,
            max_vertices: 5_000_000,
            max_triangles: 10_000_000,
            max_depth: 64,
        }
    }
}
