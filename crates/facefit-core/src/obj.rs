//! Wavefront OBJ import, with materials from MTL bytes the caller supplies.
//!
//! Supported: `v` (optional `w` or trailing `r g b` colours, ignored), `vt`, `vn`, `f` with
//! `v`, `v/vt`, `v//vn` and `v/vt/vn` corners and negative (relative) indices, `o`/`g`
//! groups, `usemtl`, `mtllib`, `s` smoothing groups, `#` comments, `\` line continuation,
//! CRLF line ends and a UTF-8 byte-order mark. Other statements (`l`, `p`, curves…) are
//! skipped with a warning.
//!
//! What the importer guarantees:
//! - [`Mesh::positions`] holds every `v` in file order, used or not, so data indexed by OBJ
//!   vertex number (landmark bindings, blendshape deltas) stays valid.
//! - Render vertices are the distinct `(v, vt, vn)` corners in first-appearance order;
//!   corners without `vn` are also split by smoothing group (and per face for `s off`), so
//!   recomputed normals keep hard edges.
//! - UVs are stored as `(u, 1 − v)` (glTF's top-down convention).
//! - Triangles keep the face winding. A quad is split along its shorter diagonal unless only
//!   the other diagonal gives two triangles facing the quad's way (a concave quad); larger
//!   polygons are ear-clipped in their best-fit (Newell) plane, falling back to a fan (with
//!   a warning) when the polygon is degenerate or self-intersecting, or when the file's
//!   ear-clipping work budget ([`EAR_CLIP_WORK_PER_BYTE`]) is spent.
//! - One [`Part`] per `(group, material)` pair, in first-appearance order: triangles are
//!   regrouped so each part is one contiguous range.
//! - Faces may only refer to vertices defined on earlier lines.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};

use nalgebra::{Point3, Vector3};

use crate::error::{ImportError, ImportErrorKind, ImportLimits, Location};
use crate::mesh::{Imported, Material, Mesh, Part, SourceObject};

const FORMAT: &str = "OBJ";
const MTL_FORMAT: &str = "MTL";

/// Ear clipping costs O(n²)–O(n³) for an n-gon, so hostile input could make it the
/// bottleneck: a file may spend this many point-in-triangle tests per input byte on it,
/// after which remaining polygons are fanned. A convex n-gon costs about n²/2, its line
/// about 35·n bytes: polygons up to a few thousand corners are always ear-clipped.
pub const EAR_CLIP_WORK_PER_BYTE: u64 = 64;

/// Marks an absent `vt`/`vn` in a corner.
const NONE: u32 = u32::MAX;

/// Imports an OBJ file without materials: `usemtl` names still become (default-coloured)
/// materials. Equivalent to [`import_obj_with_mtl`] with no MTL.
///
/// Coordinates are kept in the file's units and frame.
pub fn import_obj(bytes: &[u8], limits: &ImportLimits) -> Result<Imported, ImportError> {
    import_obj_with_mtl(bytes, None, limits)
}

/// Imports an OBJ file; `mtl` is the content of its material library (see
/// [`mtl_libraries`]; several libraries may be passed concatenated). From the MTL, `Kd`
/// (taken as the linear base colour), `d`/`Tr` (alpha) and `map_Kd` (texture file name)
/// are used.
///
/// Errors name the line (of the OBJ, or of the MTL with format `"MTL"`). Time and memory
/// are linear in the input size (ear clipping included, see [`EAR_CLIP_WORK_PER_BYTE`]).
pub fn import_obj_with_mtl(
    bytes: &[u8],
    mtl: Option<&[u8]>,
    limits: &ImportLimits,
) -> Result<Imported, ImportError> {
    let text = decode_text(FORMAT, bytes, limits)?;
    let library = match mtl {
        Some(mtl) => Some(parse_mtl(decode_text(MTL_FORMAT, mtl, limits)?)?),
        None => None,
    };
    let mut parser = Parser::new(
        Counts::scan(text, limits)?,
        EAR_CLIP_WORK_PER_BYTE.saturating_mul(text.len() as u64),
    );
    for (line, statement) in logical_lines(text) {
        parser.statement(line, &statement)?;
    }
    parser.finish(library)
}

/// The material library file names named by `mtllib` statements, in file order, so the
/// caller knows which files to read for [`import_obj_with_mtl`]. Invalid UTF-8 is replaced,
/// never an error: the import itself reports it.
pub fn mtl_libraries(bytes: &[u8]) -> Vec<String> {
    let text = String::from_utf8_lossy(bytes);
    let mut names = Vec::new();
    for (_, line) in logical_lines(&text) {
        if let Some(("mtllib", args)) = statement(&line) {
            names.extend(args.split_ascii_whitespace().map(String::from));
        }
    }
    names
}

/// Checks the size limit, strips a UTF-8 byte-order mark and validates UTF-8.
fn decode_text<'a>(
    format: &'static str,
    bytes: &'a [u8],
    limits: &ImportLimits,
) -> Result<&'a str, ImportError> {
    if bytes.len() as u64 > limits.max_bytes {
        return Err(ImportError::new(
            format,
            Location::File,
            ImportErrorKind::TooLarge {
                what: "input size in bytes",
                value: bytes.len() as u64,
                limit: limits.max_bytes,
            },
        ));
    }
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        ImportError::new(format, Location::Line(line), ImportErrorKind::NotUtf8)
    })
}

/// Logical lines with their 1-based starting line number: a physical line ending in `\`
/// is joined to the next with a space; `\r` before `\n` is dropped.
fn logical_lines(text: &str) -> impl Iterator<Item = (usize, Cow<'_, str>)> {
    let mut physical = text.split('\n').map(|l| l.strip_suffix('\r').unwrap_or(l));
    let mut number = 0;
    std::iter::from_fn(move || {
        let mut line = Cow::Borrowed(physical.next()?);
        number += 1;
        let start = number;
        while line.ends_with('\\') {
            let mut joined = line.into_owned();
            joined.pop();
            joined.push(' ');
            if let Some(next) = physical.next() {
                number += 1;
                joined.push_str(next);
            }
            line = Cow::Owned(joined);
        }
        Some((start, line))
    })
}

/// Splits a line into its keyword and the trimmed rest, after removing a `#` comment;
/// `None` for a blank or comment line.
fn statement(line: &str) -> Option<(&str, &str)> {
    let content = line.split('#').next().unwrap_or_default().trim();
    if content.is_empty() {
        return None;
    }
    Some(
        match content.split_once(|c: char| c.is_ascii_whitespace()) {
            Some((keyword, rest)) => (keyword, rest.trim_start()),
            None => (content, ""),
        },
    )
}

fn syntax(format: &'static str, line: usize, message: String) -> ImportError {
    ImportError::new(
        format,
        Location::Line(line),
        ImportErrorKind::Syntax(message),
    )
}

/// A token quoted for an error message, cut short so hostile input cannot bloat it.
fn quoted(token: &str) -> String {
    const MAX: usize = 40;
    if token.chars().count() > MAX {
        format!("{:?}…", token.chars().take(MAX).collect::<String>())
    } else {
        format!("{token:?}")
    }
}

/// Parses a finite number; `what` names the statement for the error.
fn number(
    format: &'static str,
    line: usize,
    token: &str,
    what: &'static str,
) -> Result<f64, ImportError> {
    let value: f64 = token.parse().map_err(|_| {
        syntax(
            format,
            line,
            format!("{what}: bad number {}", quoted(token)),
        )
    })?;
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ImportError::new(
            format,
            Location::Line(line),
            ImportErrorKind::NonFinite { what },
        ))
    }
}

/// Narrows a finite number to a finite f32.
fn single(
    format: &'static str,
    line: usize,
    value: f64,
    what: &'static str,
) -> Result<f32, ImportError> {
    let narrow = value as f32;
    if narrow.is_finite() {
        Ok(narrow)
    } else {
        Err(ImportError::new(
            format,
            Location::Line(line),
            ImportErrorKind::NonFinite { what },
        ))
    }
}

/// Parses between `min` and `max` numbers (all of the statement's arguments).
fn numbers<const MAX: usize>(
    format: &'static str,
    line: usize,
    args: &str,
    min: usize,
    what: &'static str,
) -> Result<([f64; MAX], usize), ImportError> {
    let mut values = [0.0; MAX];
    let mut n = 0;
    for token in args.split_ascii_whitespace() {
        if n == MAX {
            return Err(syntax(
                format,
                line,
                format!("{what}: more than {MAX} numbers"),
            ));
        }
        values[n] = number(format, line, token, what)?;
        n += 1;
    }
    if n < min {
        return Err(syntax(
            format,
            line,
            format!("{what}: expected at least {min} numbers, found {n}"),
        ));
    }
    Ok((values, n))
}

/// Element counts found by a first pass, which also enforces the limits before anything
/// is allocated.
struct Counts {
    positions: usize,
    uvs: usize,
    normals: usize,
}

impl Counts {
    fn scan(text: &str, limits: &ImportLimits) -> Result<Self, ImportError> {
        let too_large = |line, what, value, limit| {
            ImportError::new(
                FORMAT,
                Location::Line(line),
                ImportErrorKind::TooLarge { what, value, limit },
            )
        };
        let mut counts = Counts {
            positions: 0,
            uvs: 0,
            normals: 0,
        };
        let mut triangles = 0u64;
        // Render-vertex indices are u32.
        let max_vertices = limits.max_vertices.min(u64::from(NONE) - 1);
        for (line, text) in logical_lines(text) {
            match statement(&text) {
                Some(("v", _)) => {
                    counts.positions += 1;
                    if counts.positions as u64 > max_vertices {
                        return Err(too_large(
                            line,
                            "vertices",
                            counts.positions as u64,
                            max_vertices,
                        ));
                    }
                }
                Some(("vt", _)) => counts.uvs += 1,
                Some(("vn", _)) => counts.normals += 1,
                Some(("f", args)) => {
                    let corners = args.split_ascii_whitespace().count() as u64;
                    triangles += corners.saturating_sub(2);
                    if triangles > limits.max_triangles {
                        return Err(too_large(
                            line,
                            "triangles",
                            triangles,
                            limits.max_triangles,
                        ));
                    }
                }
                _ => {}
            }
        }
        Ok(counts)
    }
}

/// One face corner: OBJ indices resolved to 0-based, [`NONE`] where absent.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct Corner {
    v: u32,
    vt: u32,
    vn: u32,
    /// For a corner without `vn`: its smoothing group, or for `s off` a number unique to
    /// its face (above `u32::MAX`), so that corners of different groups — and faceted
    /// faces — never share a render vertex and `Mesh::recompute_normals` keeps their
    /// edges hard. Zero when the file gives the normal.
    split: u64,
}

/// The triangles of one `(group, material)` pair.
struct Bucket {
    group: Option<String>,
    material: Option<String>,
    triangles: Vec<[u32; 3]>,
    smoothing: Vec<u32>,
}

/// The state of one OBJ parse.
struct Parser {
    positions: Vec<Point3<f64>>,
    /// `vt` as `(u, 1 − v)`.
    uvs: Vec<[f32; 2]>,
    /// `vn` as written (not yet normalised).
    normals: Vec<Vector3<f64>>,
    /// The corner of each render vertex, and the reverse map.
    corners: Vec<Corner>,
    vertex_of_corner: HashMap<Corner, u32>,
    buckets: Vec<Bucket>,
    bucket_of_key: HashMap<(Option<String>, Option<String>), usize>,
    /// Bucket of the current group and material, until either changes.
    current: Option<usize>,
    group: Option<String>,
    material: Option<String>,
    smoothing: u32,
    /// Faces read so far (numbers the faceted faces' corners apart).
    faces_read: u64,
    mtllibs: Vec<String>,
    /// Skipped statements: keyword → (count, first line).
    skipped: BTreeMap<String, (usize, usize)>,
    /// Polygons fanned instead of ear-clipped: (count, first line).
    fanned: (usize, usize),
    /// Point-in-triangle tests ear clipping may still spend.
    ear_clip_budget: u64,
    /// Per-face scratch: render vertices and positions of the corners.
    face: Vec<u32>,
    face_points: Vec<Point3<f64>>,
    face_triangles: Vec<[usize; 3]>,
}

impl Parser {
    fn new(counts: Counts, ear_clip_budget: u64) -> Self {
        Parser {
            positions: Vec::with_capacity(counts.positions),
            uvs: Vec::with_capacity(counts.uvs),
            normals: Vec::with_capacity(counts.normals),
            corners: Vec::with_capacity(counts.positions),
            vertex_of_corner: HashMap::with_capacity(counts.positions),
            buckets: Vec::new(),
            bucket_of_key: HashMap::new(),
            current: None,
            group: None,
            material: None,
            // No `s` statement at all means smooth.
            smoothing: 1,
            faces_read: 0,
            mtllibs: Vec::new(),
            skipped: BTreeMap::new(),
            fanned: (0, 0),
            ear_clip_budget,
            face: Vec::new(),
            face_points: Vec::new(),
            face_triangles: Vec::new(),
        }
    }

    fn statement(&mut self, line: usize, text: &str) -> Result<(), ImportError> {
        let Some((keyword, args)) = statement(text) else {
            return Ok(());
        };
        match keyword {
            "v" => {
                // x y z, then optionally w and/or r g b.
                let (xyz, _) = numbers::<7>(FORMAT, line, args, 3, "v")?;
                self.positions.push(Point3::new(xyz[0], xyz[1], xyz[2]));
            }
            "vt" => {
                let (uvw, _) = numbers::<3>(FORMAT, line, args, 1, "vt")?;
                let [u, v] = [uvw[0], 1.0 - uvw[1]].map(|c| single(FORMAT, line, c, "vt"));
                self.uvs.push([u?, v?]);
            }
            "vn" => {
                let (xyz, _) = numbers::<3>(FORMAT, line, args, 3, "vn")?;
                self.normals.push(Vector3::new(xyz[0], xyz[1], xyz[2]));
            }
            "f" => self.face(line, args)?,
            "o" | "g" => {
                self.group = (!args.is_empty()).then(|| args.to_string());
                self.current = None;
            }
            "usemtl" => {
                self.material = (!args.is_empty()).then(|| args.to_string());
                self.current = None;
            }
            "s" => {
                let group: u32 = match args {
                    "off" => 0,
                    _ => args.parse().map_err(|_| {
                        syntax(FORMAT, line, format!("s: bad group {}", quoted(args)))
                    })?,
                };
                // OBJ groups are numbers, the mesh's are bits: fold them onto 32 bits.
                self.smoothing = match group {
                    0 => 0,
                    g => 1 << ((g - 1) % 32),
                };
            }
            "mtllib" => self
                .mtllibs
                .extend(args.split_ascii_whitespace().map(String::from)),
            _ => {
                let entry = self.skipped.entry(keyword.to_string()).or_insert((0, line));
                entry.0 += 1;
            }
        }
        Ok(())
    }

    /// Resolves one OBJ index (1-based, or negative = relative to the end) against the
    /// `count` elements defined so far.
    fn index(
        line: usize,
        token: &str,
        count: usize,
        what: &'static str,
    ) -> Result<u32, ImportError> {
        let index: i64 = token.parse().map_err(|_| {
            syntax(
                FORMAT,
                line,
                format!("f: bad {what} index {}", quoted(token)),
            )
        })?;
        let resolved = if index > 0 {
            index - 1
        } else {
            count as i64 + index
        };
        if index == 0 || resolved < 0 || resolved >= count as i64 {
            return Err(ImportError::new(
                FORMAT,
                Location::Line(line),
                ImportErrorKind::IndexOutOfRange { what, index, count },
            ));
        }
        // `count` fits u32: the pre-scan capped positions, and uv/normal counts are at
        // most the input size in lines.
        Ok(resolved as u32)
    }

    fn corner(&self, line: usize, token: &str) -> Result<Corner, ImportError> {
        let mut fields = token.split('/');
        let (v, vt, vn) = (
            fields.next().unwrap_or_default(),
            fields.next(),
            fields.next(),
        );
        if fields.next().is_some() {
            return Err(syntax(
                FORMAT,
                line,
                format!("f: bad corner {}", quoted(token)),
            ));
        }
        let optional = |field: Option<&str>, count, what| match field {
            Some(field) if !field.is_empty() => Self::index(line, field, count, what),
            _ => Ok(NONE),
        };
        let vn = optional(vn, self.normals.len(), "normal")?;
        let split = match (vn, self.smoothing) {
            (NONE, 0) => (1 << 32) + self.faces_read,
            (NONE, group) => u64::from(group),
            _ => 0,
        };
        Ok(Corner {
            v: Self::index(line, v, self.positions.len(), "vertex")?,
            vt: optional(vt, self.uvs.len(), "texture vertex")?,
            vn,
            split,
        })
    }

    /// The render vertex of a corner, created on first appearance.
    fn render_vertex(&mut self, line: usize, corner: Corner) -> Result<u32, ImportError> {
        if let Some(&r) = self.vertex_of_corner.get(&corner) {
            return Ok(r);
        }
        let new = u32::try_from(self.corners.len())
            .ok()
            .filter(|&n| n != NONE)
            .ok_or_else(|| {
                ImportError::new(
                    FORMAT,
                    Location::Line(line),
                    ImportErrorKind::TooLarge {
                        what: "render vertices",
                        value: self.corners.len() as u64 + 1,
                        limit: u64::from(NONE) - 1,
                    },
                )
            })?;
        self.corners.push(corner);
        self.vertex_of_corner.insert(corner, new);
        Ok(new)
    }

    fn face(&mut self, line: usize, args: &str) -> Result<(), ImportError> {
        self.faces_read += 1;
        let mut face = std::mem::take(&mut self.face);
        face.clear();
        for token in args.split_ascii_whitespace() {
            let corner = self.corner(line, token)?;
            face.push(self.render_vertex(line, corner)?);
        }
        if face.len() < 3 {
            return Err(syntax(
                FORMAT,
                line,
                format!("f: a face needs at least 3 vertices, found {}", face.len()),
            ));
        }
        self.face_points.clear();
        self.face_points.extend(
            face.iter()
                .map(|&r| self.positions[self.corners[r as usize].v as usize]),
        );
        self.face_triangles.clear();
        if !triangulate(
            &self.face_points,
            &mut self.face_triangles,
            &mut self.ear_clip_budget,
        ) {
            if self.fanned.0 == 0 {
                self.fanned.1 = line;
            }
            self.fanned.0 += 1;
        }
        let smoothing = self.smoothing;
        let bucket = self.bucket();
        let bucket = &mut self.buckets[bucket];
        bucket
            .triangles
            .extend(self.face_triangles.iter().map(|t| t.map(|c| face[c])));
        bucket
            .smoothing
            .extend(std::iter::repeat_n(smoothing, self.face_triangles.len()));
        self.face = face;
        Ok(())
    }

    /// The index of the bucket of the current group and material.
    fn bucket(&mut self) -> usize {
        if let Some(index) = self.current {
            return index;
        }
        let key = (self.group.clone(), self.material.clone());
        let next = self.buckets.len();
        let index = *self.bucket_of_key.entry(key).or_insert(next);
        if index == next {
            self.buckets.push(Bucket {
                group: self.group.clone(),
                material: self.material.clone(),
                triangles: Vec::new(),
                smoothing: Vec::new(),
            });
        }
        self.current = Some(index);
        index
    }

    fn finish(self, library: Option<Vec<Material>>) -> Result<Imported, ImportError> {
        if self.buckets.is_empty() {
            return Err(ImportError::new(
                FORMAT,
                Location::File,
                ImportErrorKind::Empty,
            ));
        }
        let mut warnings = Vec::new();
        for (keyword, (count, line)) in &self.skipped {
            warnings.push(format!(
                "skipped {count} unsupported `{keyword}` statement(s), first on line {line}"
            ));
        }
        if self.fanned.0 > 0 {
            warnings.push(format!(
                "{} polygon(s) could not be ear-clipped (degenerate, self-intersecting, or \
                 the file's ear-clipping budget was spent) and were fanned, first on line {}",
                self.fanned.0, self.fanned.1
            ));
        }

        // Materials: one per distinct `usemtl` name, in first-appearance order.
        // An MTL name defined twice keeps its first definition.
        let mut library_index: HashMap<&str, &Material> = HashMap::new();
        for material in library.iter().flatten() {
            library_index.entry(&material.name).or_insert(material);
        }
        let mut materials: Vec<Material> = Vec::new();
        let mut material_index: HashMap<&str, usize> = HashMap::new();
        let mut material_of_bucket = Vec::with_capacity(self.buckets.len());
        for bucket in &self.buckets {
            material_of_bucket.push(bucket.material.as_deref().map(|name| {
                *material_index.entry(name).or_insert_with(|| {
                    let found = library_index.get(name);
                    if found.is_none() && library.is_some() {
                        warnings.push(format!("material {name:?} is not in the MTL"));
                    }
                    materials.push(found.map_or_else(|| Material::named(name), |&m| m.clone()));
                    materials.len() - 1
                })
            }));
        }
        if library.is_none() && !self.mtllibs.is_empty() {
            warnings.push(format!(
                "material library {} not loaded (pass its bytes to import_obj_with_mtl); \
                 materials have default colours",
                self.mtllibs.join(", ")
            ));
        }

        let names = part_names(&self.buckets);
        let total: usize = self.buckets.iter().map(|b| b.triangles.len()).sum();
        let mut triangles = Vec::with_capacity(total);
        let mut smoothing_groups = Vec::with_capacity(total);
        let mut parts = Vec::with_capacity(self.buckets.len());
        for ((bucket, name), material) in
            self.buckets.into_iter().zip(names).zip(material_of_bucket)
        {
            let start = triangles.len();
            triangles.extend(bucket.triangles);
            smoothing_groups.extend(bucket.smoothing);
            parts.push(Part {
                name,
                material,
                triangles: start..triangles.len(),
            });
        }

        let objects = source_objects(
            &parts,
            &materials,
            &triangles,
            &self.corners,
            self.positions.len(),
            self.uvs.len(),
        );

        let has_uvs = self.corners.iter().any(|c| c.vt != NONE);
        let uvs = has_uvs.then(|| {
            if self.corners.iter().any(|c| c.vt == NONE) {
                warnings.push("some face corners have no vt; their UVs are (0, 0)".into());
            }
            self.corners
                .iter()
                .map(|c| self.uvs.get(c.vt as usize).copied().unwrap_or([0.0, 0.0]))
                .collect()
        });
        // File normals are used only if every corner has one of non-zero length.
        let normals: Option<Vec<Vector3<f32>>> = self
            .corners
            .iter()
            .map(|c| {
                let n = self.normals.get(c.vn as usize)?;
                // Scaled first, so that huge components cannot overflow the norm.
                let largest = n.amax();
                (largest > 0.0).then(|| (n / largest).normalize().cast::<f32>())
            })
            .collect();
        if normals.is_none() && !self.normals.is_empty() {
            warnings
                .push("some face corners have no usable vn; all normals were recomputed".into());
        }

        let mut mesh = Mesh {
            positions: self.positions,
            vertex_position: self.corners.iter().map(|c| c.v).collect(),
            uvs,
            normals,
            triangles,
            smoothing_groups,
            parts,
            materials,
            morph_targets: Vec::new(),
        };
        if mesh.normals.is_none() {
            mesh.recompute_normals();
        }
        Ok(Imported {
            mesh,
            objects,
            warnings,
        })
    }
}

/// Part names: the group, else the material, else `default`; a group split by several
/// materials gets `group/material` names.
fn part_names(buckets: &[Bucket]) -> Vec<String> {
    let base = |b: &Bucket| {
        b.group
            .as_deref()
            .or(b.material.as_deref())
            .unwrap_or("default")
            .to_string()
    };
    let mut uses: HashMap<String, usize> = HashMap::new();
    for bucket in buckets {
        *uses.entry(base(bucket)).or_default() += 1;
    }
    buckets
        .iter()
        .map(|b| match (&b.group, &b.material) {
            (Some(g), Some(m)) if uses[g] > 1 => format!("{g}/{m}"),
            _ => base(b),
        })
        .collect()
}

/// What the file says about each part: distinct `v` and `vt` referenced (all `v` for a
/// single-part file, so the count matches the file's `v` lines), triangles after
/// triangulation, and whether every corner had a `vn`.
fn source_objects(
    parts: &[Part],
    materials: &[Material],
    triangles: &[[u32; 3]],
    corners: &[Corner],
    positions: usize,
    uvs: usize,
) -> Vec<SourceObject> {
    // Stamps: the last part that counted each position / uv.
    let mut position_seen = vec![usize::MAX; positions];
    let mut uv_seen = vec![usize::MAX; uvs];
    parts
        .iter()
        .enumerate()
        .map(|(i, part)| {
            let (mut vertices, mut part_uvs, mut normals) = (0, 0, true);
            for &r in triangles[part.triangles.clone()].iter().flatten() {
                let c = corners[r as usize];
                if position_seen[c.v as usize] != i {
                    position_seen[c.v as usize] = i;
                    vertices += 1;
                }
                if let Some(seen) = uv_seen.get_mut(c.vt as usize)
                    && *seen != i
                {
                    *seen = i;
                    part_uvs += 1;
                }
                normals &= c.vn != NONE;
            }
            SourceObject {
                name: part.name.clone(),
                vertices: if parts.len() == 1 {
                    positions
                } else {
                    vertices
                },
                triangles: part.triangles.len(),
                uvs: part_uvs,
                normals,
                material: part.material.map(|m| materials[m].name.clone()),
            }
        })
        .collect()
}

/// Triangulates a polygon given its corner positions, appending corner-index triangles
/// with the polygon's winding. Returns `false` if it had to fall back to a fan.
fn triangulate(points: &[Point3<f64>], out: &mut Vec<[usize; 3]>, budget: &mut u64) -> bool {
    match points.len() {
        3 => {
            out.push([0, 1, 2]);
            true
        }
        4 => {
            out.extend(split_quad([points[0], points[1], points[2], points[3]]));
            true
        }
        _ => ear_clip(points, out, budget),
    }
}

/// Splits a quad `abcd` along its shorter diagonal, unless only the other one yields two
/// triangles that face the quad's way (the quad is concave at one end of the shorter).
fn split_quad(p: [Point3<f64>; 4]) -> [[usize; 3]; 2] {
    let facing = (p[2] - p[0]).cross(&(p[3] - p[1]));
    let valid = |split: &[[usize; 3]; 2]| {
        split
            .iter()
            .all(|&[i, j, k]| (p[j] - p[i]).cross(&(p[k] - p[i])).dot(&facing) > 0.0)
    };
    let ac = [[0, 1, 2], [0, 2, 3]];
    let bd = [[0, 1, 3], [1, 2, 3]];
    let (shorter, longer) = if (p[2] - p[0]).norm_squared() <= (p[3] - p[1]).norm_squared() {
        (ac, bd)
    } else {
        (bd, ac)
    };
    if valid(&shorter) || !valid(&longer) {
        shorter
    } else {
        longer
    }
}

/// Fans a ring of corner indices from its first corner.
fn fan(ring: &[usize], out: &mut Vec<[usize; 3]>) {
    out.extend(ring.windows(2).skip(1).map(|w| [ring[0], w[0], w[1]]));
}

/// Ear clipping in the polygon's Newell plane, spending one unit of `budget` per
/// point-in-triangle test. Returns `false` (after fanning what is left) if no ear can be
/// found, i.e. the polygon is degenerate or self-intersecting, or the budget runs out.
fn ear_clip(points: &[Point3<f64>], out: &mut Vec<[usize; 3]>, budget: &mut u64) -> bool {
    let n = points.len();
    let mut normal = Vector3::zeros();
    for (i, a) in points.iter().enumerate() {
        let b = points[(i + 1) % n];
        normal += Vector3::new(
            (a.y - b.y) * (a.z + b.z),
            (a.z - b.z) * (a.x + b.x),
            (a.x - b.x) * (a.y + b.y),
        );
    }
    let mut ring: Vec<usize> = (0..n).collect();
    let Some(normal) = normal.try_normalize(0.0) else {
        fan(&ring, out);
        return false;
    };
    // A basis (u, w) of the plane with u × w = normal, so the polygon winds
    // counter-clockwise in (u, w) coordinates.
    let axis = if normal.x.abs() < 0.5 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = normal.cross(&axis).normalize();
    let w = normal.cross(&u);
    let flat: Vec<[f64; 2]> = points
        .iter()
        .map(|p| [p.coords.dot(&u), p.coords.dot(&w)])
        .collect();
    let cross = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    };
    while ring.len() > 3 {
        let m = ring.len();
        let ear = (0..m).find(|&i| {
            if *budget < m as u64 {
                return false;
            }
            *budget -= m as u64;
            let [a, b, c] = [ring[(i + m - 1) % m], ring[i], ring[(i + 1) % m]];
            let [pa, pb, pc] = [flat[a], flat[b], flat[c]];
            cross(pa, pb, pc) > 0.0
                && ring.iter().all(|&j| {
                    let q = flat[j];
                    j == a
                        || j == b
                        || j == c
                        || cross(pa, pb, q) < 0.0
                        || cross(pb, pc, q) < 0.0
                        || cross(pc, pa, q) < 0.0
                })
        });
        let Some(i) = ear else {
            fan(&ring, out);
            return false;
        };
        out.push([ring[(i + m - 1) % m], ring[i], ring[(i + 1) % m]]);
        ring.remove(i);
    }
    out.push([ring[0], ring[1], ring[2]]);
    true
}

/// Parses an MTL library into materials (names as written; later duplicates lose).
fn parse_mtl(text: &str) -> Result<Vec<Material>, ImportError> {
    let mut materials: Vec<Material> = Vec::new();
    for (line, text) in logical_lines(text) {
        let Some((keyword, args)) = statement(&text) else {
            continue;
        };
        if keyword == "newmtl" {
            materials.push(Material::named(args));
            continue;
        }
        if !matches!(keyword, "Kd" | "d" | "Tr" | "map_Kd") {
            // Ka, Ks, Ns, illum, other maps…: nothing facefit's PBR material carries.
            continue;
        }
        let Some(material) = materials.last_mut() else {
            return Err(syntax(
                MTL_FORMAT,
                line,
                format!("{keyword} before any newmtl"),
            ));
        };
        match keyword {
            "Kd" => {
                let (rgb, n) = numbers::<3>(MTL_FORMAT, line, args, 1, "Kd")?;
                // `Kd r` means grey r.
                let rgb = if n == 1 { [rgb[0]; 3] } else { rgb };
                for (c, v) in material.base_color.iter_mut().zip(rgb) {
                    *c = single(MTL_FORMAT, line, v, "Kd")?;
                }
            }
            "d" | "Tr" => {
                // `d -halo 0.5`: the factor is the last token.
                let token = args.split_ascii_whitespace().last().unwrap_or_default();
                let what = if keyword == "d" { "d" } else { "Tr" };
                let value = number(MTL_FORMAT, line, token, what)?;
                let alpha = if keyword == "d" { value } else { 1.0 - value };
                material.base_color[3] = single(MTL_FORMAT, line, alpha, what)?;
            }
            _ => {
                // `map_Kd -o 0 0 file.png`: with options, the file name is the last token.
                let file = if args.starts_with('-') {
                    args.split_ascii_whitespace().last().unwrap_or_default()
                } else {
                    args
                };
                material.base_color_texture = (!file.is_empty()).then(|| file.to_string());
            }
        }
    }
    Ok(materials)
}
