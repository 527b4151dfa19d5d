//! facefit's packed template format: a small, versioned, little-endian binary that loads
//! in milliseconds (no text parsing, no normal smoothing beyond one pass).
//!
//! Layout: the 8-byte magic `FFTMPL01`, then sections `tag:[u8;4] len:u32 payload`, in
//! this order: `META` (name, description), `POSN` (positions, f32 metres), `VERT`
//! (render vertex → position, UV), `TRIS` (triangles, smoothing groups), `MATL`
//! (materials), `PART` (parts with kind), `REGN` (region id per position), `LMKS` (one
//! entry per scheme: name and a binding per landmark). Strings are `u32 len` + UTF-8.
//! Every count is checked against the bytes that remain before anything is allocated,
//! so a corrupt file is an error, never a panic or a huge allocation.

use nalgebra::Point3;

use crate::landmarks::{self, ViewSet};
use crate::mesh::{Material, Mesh, Part};
use crate::regions::Region;

use super::{Binding, PartKind, SchemeBinding, SurfacePoint, Template};

pub(crate) const TEMPLATE_MAGIC: &[u8; 8] = b"FFTMPL01";

/// Why packed bytes could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PackError {
    #[error("not a packed facefit {0} (bad magic)")]
    BadMagic(&'static str),
    #[error("truncated at byte {offset} while reading {what}")]
    Truncated { offset: usize, what: &'static str },
    #[error("byte {offset}: {what}")]
    Invalid { offset: usize, what: String },
    #[error("packed mesh is invalid: {0}")]
    Mesh(#[from] crate::mesh::MeshError),
}

/// Little-endian writer.
#[derive(Default)]
pub(crate) struct Writer {
    pub bytes: Vec<u8>,
}

impl Writer {
    pub fn u8(&mut self, v: u8) {
        self.bytes.push(v);
    }
    pub fn u16(&mut self, v: u16) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.bytes.extend_from_slice(s.as_bytes());
    }
    /// Writes `tag`, then the section that `body` writes, prefixed by its length.
    pub fn section(&mut self, tag: &[u8; 4], body: impl FnOnce(&mut Writer)) {
        let mut inner = Writer::default();
        body(&mut inner);
        self.bytes.extend_from_slice(tag);
        self.u32(inner.bytes.len() as u32);
        self.bytes.extend_from_slice(&inner.bytes);
    }
}

/// Bounds-checked little-endian reader.
pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    pub pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }
    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }
    pub fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], PackError> {
        if n > self.remaining() {
            return Err(PackError::Truncated {
                offset: self.pos,
                what,
            });
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], PackError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }
    pub fn u8(&mut self, what: &'static str) -> Result<u8, PackError> {
        Ok(self.array::<1>(what)?[0])
    }
    pub fn u32(&mut self, what: &'static str) -> Result<u32, PackError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub fn i32(&mut self, what: &'static str) -> Result<i32, PackError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    pub fn f32(&mut self, what: &'static str) -> Result<f32, PackError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    pub fn str(&mut self, what: &'static str) -> Result<String, PackError> {
        let n = self.u32(what)? as usize;
        let at = self.pos;
        let raw = self.take(n, what)?;
        String::from_utf8(raw.to_vec())
            .map_err(|_| self.invalid_at(at, format!("{what} is not UTF-8")))
    }
    /// Reads a count of items that each take at least `item_bytes`, refusing counts the
    /// remaining input cannot hold.
    pub fn count(&mut self, item_bytes: usize, what: &'static str) -> Result<usize, PackError> {
        let n = self.u32(what)? as usize;
        if n.saturating_mul(item_bytes) > self.remaining() {
            return Err(PackError::Truncated {
                offset: self.pos,
                what,
            });
        }
        Ok(n)
    }
    /// Checks that a section was read to its end.
    pub fn end(&self) -> Result<(), PackError> {
        if self.remaining() == 0 {
            Ok(())
        } else {
            Err(self.invalid(format!(
                "{} unread bytes at the end of the section",
                self.remaining()
            )))
        }
    }
    pub fn invalid(&self, what: impl Into<String>) -> PackError {
        self.invalid_at(self.pos, what)
    }
    fn invalid_at(&self, offset: usize, what: impl Into<String>) -> PackError {
        PackError::Invalid {
            offset,
            what: what.into(),
        }
    }
    /// Reads the header of the next section and checks its tag.
    pub fn section(&mut self, tag: &[u8; 4]) -> Result<Reader<'a>, PackError> {
        let at = self.pos;
        let got = self.array::<4>("section tag")?;
        if &got != tag {
            return Err(self.invalid_at(
                at,
                format!(
                    "expected section {}, found {}",
                    String::from_utf8_lossy(tag),
                    String::from_utf8_lossy(&got)
                ),
            ));
        }
        let len = self.u32("section length")? as usize;
        let start = self.pos;
        let body = self.take(len, "section body")?;
        Ok(Reader {
            bytes: &self.bytes[..start + body.len()],
            pos: start,
        })
    }
}

/// Encodes a template (normals are not stored: they are recomputed on decode).
pub fn encode_template(t: &Template) -> Vec<u8> {
    let m = &t.mesh;
    let mut w = Writer::default();
    w.bytes.extend_from_slice(TEMPLATE_MAGIC);
    w.section(b"META", |w| {
        w.str(&t.name);
        w.str(&t.description);
    });
    w.section(b"POSN", |w| {
        w.u32(m.positions.len() as u32);
        for p in &m.positions {
            for c in p.iter() {
                w.f32(*c as f32);
            }
        }
    });
    w.section(b"VERT", |w| {
        w.u32(m.vertex_count() as u32);
        let uvs = m.uvs.as_deref();
        w.u8(uvs.is_some() as u8);
        for (v, &p) in m.vertex_position.iter().enumerate() {
            w.u32(p);
            if let Some(uvs) = uvs {
                w.f32(uvs[v][0]);
                w.f32(uvs[v][1]);
            }
        }
    });
    w.section(b"TRIS", |w| {
        w.u32(m.triangles.len() as u32);
        for (tri, g) in m.triangles.iter().zip(&m.smoothing_groups) {
            for &v in tri {
                w.u32(v);
            }
            w.u32(*g);
        }
    });
    w.section(b"MATL", |w| {
        w.u32(m.materials.len() as u32);
        for mat in &m.materials {
            w.str(&mat.name);
            for c in mat.base_color {
                w.f32(c);
            }
        }
    });
    w.section(b"PART", |w| {
        w.u32(m.parts.len() as u32);
        for (part, kind) in m.parts.iter().zip(&t.part_kinds) {
            w.str(&part.name);
            w.i32(part.material.map_or(-1, |i| i as i32));
            w.u32(part.triangles.start as u32);
            w.u32(part.triangles.end as u32);
            w.u8(*kind as u8);
        }
    });
    w.section(b"REGN", |w| {
        w.u32(t.regions.len() as u32);
        for r in &t.regions {
            w.u8(r.id());
        }
    });
    w.section(b"LMKS", |w| {
        w.u32(t.schemes.len() as u32);
        for s in &t.schemes {
            w.str(s.scheme.name);
            w.u32(s.bindings.len() as u32);
            for b in &s.bindings {
                match b.point {
                    SurfacePoint::Vertex(p) => {
                        w.u8(0);
                        w.u32(p);
                    }
                    SurfacePoint::Barycentric { triangle, weights } => {
                        w.u8(1);
                        w.u32(triangle);
                        for x in weights {
                            w.f32(x);
                        }
                    }
                }
                w.u8(b.views.0);
            }
        }
    });
    w.bytes
}

/// Decodes and validates a packed template, then recomputes its normals.
pub fn decode_template(bytes: &[u8]) -> Result<Template, PackError> {
    let mut r = Reader::new(bytes);
    if r.take(8, "magic").ok() != Some(TEMPLATE_MAGIC.as_slice()) {
        return Err(PackError::BadMagic("template"));
    }

    let mut s = r.section(b"META")?;
    let name = s.str("template name")?;
    let description = s.str("template description")?;

    s.end()?;
    let mut s = r.section(b"POSN")?;
    let n = s.count(12, "position count")?;
    let mut positions = Vec::with_capacity(n);
    for _ in 0..n {
        let x = s.f32("position")?;
        let y = s.f32("position")?;
        let z = s.f32("position")?;
        positions.push(Point3::new(x, y, z).cast::<f64>());
    }

    s.end()?;
    let mut s = r.section(b"VERT")?;
    let nv = s.count(4, "vertex count")?;
    let has_uv = s.u8("uv flag")? != 0;
    let mut vertex_position = Vec::with_capacity(nv);
    let mut uvs = has_uv.then(|| Vec::with_capacity(nv));
    for _ in 0..nv {
        vertex_position.push(s.u32("vertex position")?);
        if let Some(uvs) = uvs.as_mut() {
            uvs.push([s.f32("uv")?, s.f32("uv")?]);
        }
    }

    s.end()?;
    let mut s = r.section(b"TRIS")?;
    let nt = s.count(16, "triangle count")?;
    let mut triangles = Vec::with_capacity(nt);
    let mut smoothing_groups = Vec::with_capacity(nt);
    for _ in 0..nt {
        triangles.push([s.u32("triangle")?, s.u32("triangle")?, s.u32("triangle")?]);
        smoothing_groups.push(s.u32("smoothing group")?);
    }

    s.end()?;
    let mut s = r.section(b"MATL")?;
    let nm = s.count(20, "material count")?;
    let mut materials = Vec::with_capacity(nm);
    for _ in 0..nm {
        let mut m = Material::named(s.str("material name")?);
        for c in &mut m.base_color {
            *c = s.f32("base colour")?;
        }
        materials.push(m);
    }

    s.end()?;
    let mut s = r.section(b"PART")?;
    let np = s.count(17, "part count")?;
    let mut parts = Vec::with_capacity(np);
    let mut part_kinds = Vec::with_capacity(np);
    for _ in 0..np {
        let name = s.str("part name")?;
        let material = s.i32("part material")?;
        let start = s.u32("part start")? as usize;
        let end = s.u32("part end")? as usize;
        let kind = s.u8("part kind")?;
        let kind = PartKind::from_id(kind)
            .ok_or_else(|| s.invalid(format!("unknown part kind {kind}")))?;
        parts.push(Part {
            name,
            material: usize::try_from(material).ok(),
            triangles: start..end,
        });
        part_kinds.push(kind);
    }

    s.end()?;
    let mut s = r.section(b"REGN")?;
    let nr = s.count(1, "region count")?;
    if nr != positions.len() {
        return Err(s.invalid(format!("{nr} regions for {} positions", positions.len())));
    }
    let mut regions = Vec::with_capacity(nr);
    for _ in 0..nr {
        let id = s.u8("region")?;
        regions
            .push(Region::from_id(id).ok_or_else(|| s.invalid(format!("unknown region id {id}")))?);
    }

    s.end()?;
    let mut s = r.section(b"LMKS")?;
    let ns = s.count(8, "scheme count")?;
    let mut schemes = Vec::with_capacity(ns);
    for _ in 0..ns {
        let name = s.str("scheme name")?;
        if schemes
            .iter()
            .any(|b: &SchemeBinding| b.scheme.name == name)
        {
            return Err(s.invalid(format!("landmark scheme {name} appears twice")));
        }
        let scheme = landmarks::scheme(&name)
            .ok_or_else(|| s.invalid(format!("unknown landmark scheme {name}")))?;
        let nb = s.count(6, "binding count")?;
        if nb != scheme.landmarks.len() {
            return Err(s.invalid(format!(
                "{nb} bindings for the {} landmarks of {name}",
                scheme.landmarks.len()
            )));
        }
        let mut bindings = Vec::with_capacity(nb);
        for _ in 0..nb {
            let point = match s.u8("binding kind")? {
                0 => {
                    let p = s.u32("binding vertex")?;
                    if p as usize >= positions.len() {
                        return Err(s.invalid(format!("landmark vertex {p} out of range")));
                    }
                    SurfacePoint::Vertex(p)
                }
                1 => {
                    let triangle = s.u32("binding triangle")?;
                    if triangle as usize >= triangles.len() {
                        return Err(s.invalid(format!("landmark triangle {triangle} out of range")));
                    }
                    let weights = [s.f32("weight")?, s.f32("weight")?, s.f32("weight")?];
                    let sum: f32 = weights.iter().sum();
                    if weights.iter().any(|w| !w.is_finite() || *w < -1e-4)
                        || (sum - 1.0).abs() > 1e-3
                    {
                        return Err(
                            s.invalid(format!("landmark weights {weights:?} are not barycentric"))
                        );
                    }
                    SurfacePoint::Barycentric { triangle, weights }
                }
                k => return Err(s.invalid(format!("unknown binding kind {k}"))),
            };
            bindings.push(Binding {
                point,
                views: ViewSet(s.u8("views")?),
            });
        }
        schemes.push(SchemeBinding { scheme, bindings });
    }
    s.end()?;
    if r.remaining() != 0 {
        return Err(r.invalid("trailing bytes after the last section"));
    }

    let mut mesh = Mesh {
        positions,
        vertex_position,
        uvs,
        normals: None,
        triangles,
        smoothing_groups,
        parts,
        materials,
        morph_targets: Vec::new(),
    };
    mesh.validate()?;
    mesh.recompute_normals();
    Ok(Template {
        name,
        description,
        mesh,
        part_kinds,
        regions,
        schemes,
    })
}
