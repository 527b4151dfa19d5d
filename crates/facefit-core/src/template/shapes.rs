//! Packed blendshape sets (ICT FaceKit's 53 expression and 100 identity shapes):
//! per-position displacements quantised to 8 or 16 bits with one scale per shape, stored
//! sparsely (index list + values) when that is smaller than dense.
//!
//! Layout: magic `FFSHPS01`, `u32` position count, `u32` set count; per set: name,
//! `u8` bits, `u32` shape count; per shape: name, `f32` scale (metres per step), `u8`
//! encoding (0 dense, 1 sparse), for sparse `u32` count and that many `u32` ascending
//! indices, then `3 × bits/8` bytes per stored position (x, y, z as signed integers).
//!
//! Parsing only indexes the bytes; a shape is dequantised when asked for, so loading
//! the library costs microseconds.

use nalgebra::Vector3;

use super::pack::{PackError, Reader, Writer};

const MAGIC: &[u8; 8] = b"FFSHPS01";

/// One shape's location inside the packed bytes.
#[derive(Debug, Clone, PartialEq)]
struct ShapeEntry<'a> {
    name: String,
    scale: f32,
    /// Ascending position indices (sparse), or `None` for dense.
    indices: Option<&'a [u8]>,
    values: &'a [u8],
}

/// A named set of shapes of one bit depth.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeSet<'a> {
    pub name: String,
    /// Bits per quantised component (8 or 16).
    pub bits: u8,
    shapes: Vec<ShapeEntry<'a>>,
    positions: usize,
}

impl<'a> ShapeSet<'a> {
    pub fn len(&self) -> usize {
        self.shapes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.shapes.is_empty()
    }
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.shapes.iter().map(|s| s.name.as_str())
    }
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.shapes.iter().position(|s| s.name == name)
    }
    /// Largest quantisation error of shape `i`, in metres (half a step).
    pub fn max_error(&self, i: usize) -> f32 {
        self.shapes[i].scale * 0.5
    }
    /// Number of positions stored explicitly for shape `i` (all of them when dense).
    pub fn stored_positions(&self, i: usize) -> usize {
        let s = &self.shapes[i];
        s.indices.map_or(self.positions, |ix| ix.len() / 4)
    }

    /// Dequantises shape `i`: one displacement per template position, in metres.
    pub fn decode(&self, i: usize) -> Vec<Vector3<f32>> {
        let s = &self.shapes[i];
        let width = usize::from(self.bits / 8);
        let values = s.values.chunks_exact(3 * width).map(|c| {
            let q = |k: usize| {
                if width == 1 {
                    f32::from(c[k] as i8)
                } else {
                    f32::from(i16::from_le_bytes([c[2 * k], c[2 * k + 1]]))
                }
            };
            Vector3::new(q(0) * s.scale, q(1) * s.scale, q(2) * s.scale)
        });
        let mut out = vec![Vector3::zeros(); self.positions];
        match s.indices {
            None => out.iter_mut().zip(values).for_each(|(d, v)| *d = v),
            Some(ix) => {
                for (chunk, v) in ix.chunks_exact(4).zip(values) {
                    let p = u32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
                    out[p as usize] = v;
                }
            }
        }
        out
    }
}

/// All shape sets of a template.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeLibrary<'a> {
    /// Number of template positions each shape displaces.
    pub positions: usize,
    pub sets: Vec<ShapeSet<'a>>,
}

impl<'a> ShapeLibrary<'a> {
    pub fn set(&self, name: &str) -> Option<&ShapeSet<'a>> {
        self.sets.iter().find(|s| s.name == name)
    }

    /// Indexes packed bytes made for a template with `positions` positions, checking
    /// every count, index and length.
    pub fn parse(bytes: &'a [u8], positions: usize) -> Result<Self, PackError> {
        let mut r = Reader::new(bytes);
        if r.take(8, "magic").ok() != Some(MAGIC.as_slice()) {
            return Err(PackError::BadMagic("shape library"));
        }
        let stored = r.u32("position count")? as usize;
        if stored != positions {
            return Err(r.invalid(format!(
                "shapes are for {stored} positions, the template has {positions}"
            )));
        }
        let nsets = r.count(9, "set count")?;
        let mut sets = Vec::with_capacity(nsets);
        for _ in 0..nsets {
            let name = r.str("set name")?;
            let bits = r.u8("bits")?;
            if bits != 8 && bits != 16 {
                return Err(r.invalid(format!("set {name}: {bits} bits per component")));
            }
            let width = usize::from(bits / 8);
            let nshapes = r.count(9, "shape count")?;
            let mut shapes = Vec::with_capacity(nshapes);
            for _ in 0..nshapes {
                let shape = r.str("shape name")?;
                let scale = r.f32("shape scale")?;
                if !scale.is_finite() || scale < 0.0 {
                    return Err(r.invalid(format!("shape {shape}: scale {scale}")));
                }
                let (indices, stored) = match r.u8("encoding")? {
                    0 => (None, positions),
                    1 => {
                        let n = r.count(4, "sparse count")?;
                        let ix = r.take(4 * n, "sparse indices")?;
                        let mut prev: Option<u32> = None;
                        for c in ix.chunks_exact(4) {
                            let p = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                            if p as usize >= positions || prev.is_some_and(|q| p <= q) {
                                return Err(r.invalid(format!(
                                    "shape {shape}: sparse index {p} out of order or range"
                                )));
                            }
                            prev = Some(p);
                        }
                        (Some(ix), n)
                    }
                    e => return Err(r.invalid(format!("shape {shape}: unknown encoding {e}"))),
                };
                let len = stored
                    .checked_mul(3 * width)
                    .ok_or_else(|| r.invalid("shape too large"))?;
                let values = r.take(len, "shape values")?;
                shapes.push(ShapeEntry {
                    name: shape,
                    scale,
                    indices,
                    values,
                });
            }
            sets.push(ShapeSet {
                name,
                bits,
                shapes,
                positions,
            });
        }
        if r.remaining() != 0 {
            return Err(r.invalid("trailing bytes after the last set"));
        }
        Ok(Self { positions, sets })
    }
}

/// A set to encode: name, bits per component (8 or 16), and named per-position deltas.
pub struct ShapeSetSource<'s> {
    pub name: &'s str,
    pub bits: u8,
    pub shapes: Vec<(String, Vec<Vector3<f32>>)>,
}

/// Quantises and packs shape sets; every shape must have `positions` deltas.
pub fn encode_shapes(positions: usize, sets: &[ShapeSetSource<'_>]) -> Vec<u8> {
    let mut w = Writer::default();
    w.bytes.extend_from_slice(MAGIC);
    w.u32(positions as u32);
    w.u32(sets.len() as u32);
    for set in sets {
        assert!(set.bits == 8 || set.bits == 16, "bits must be 8 or 16");
        let qmax = if set.bits == 8 { 127.0 } else { 32767.0 };
        w.str(set.name);
        w.u8(set.bits);
        w.u32(set.shapes.len() as u32);
        for (name, deltas) in &set.shapes {
            assert_eq!(deltas.len(), positions, "shape {name}");
            let max = deltas
                .iter()
                .flat_map(|d| d.iter())
                .fold(0f32, |m, c| m.max(c.abs()));
            let scale = if max > 0.0 { max / qmax } else { 1.0 };
            let quantised: Vec<[i32; 3]> = deltas
                .iter()
                .map(|d| [0, 1, 2].map(|c| (d[c] / scale).round() as i32))
                .collect();
            let nonzero: Vec<usize> = (0..positions).filter(|&p| quantised[p] != [0; 3]).collect();
            let width = usize::from(set.bits / 8);
            let sparse = nonzero.len() * (4 + 3 * width) < positions * 3 * width;
            w.str(name);
            w.f32(scale);
            let stored: Vec<usize> = if sparse {
                w.u8(1);
                w.u32(nonzero.len() as u32);
                for &p in &nonzero {
                    w.u32(p as u32);
                }
                nonzero
            } else {
                w.u8(0);
                (0..positions).collect()
            };
            for p in stored {
                for q in quantised[p] {
                    if width == 1 {
                        w.u8(q as i8 as u8);
                    } else {
                        w.u16(q as i16 as u16);
                    }
                }
            }
        }
    }
    w.bytes
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn deltas(n: usize, seed: u32, sparse: bool) -> Vec<Vector3<f32>> {
        (0..n)
            .map(|i| {
                if sparse && i % 7 != 0 {
                    return Vector3::zeros();
                }
                let t = (i as f32 + seed as f32) * 0.37;
                Vector3::new(t.sin(), t.cos() * 0.5, (t * 1.3).sin() * 0.01) * 0.02
            })
            .collect()
    }

    #[test]
    fn round_trip_within_half_a_step_dense_and_sparse() {
        let n = 500;
        let sets = [
            ShapeSetSource {
                name: "fine",
                bits: 16,
                shapes: vec![
                    ("a".into(), deltas(n, 1, true)),
                    ("b".into(), deltas(n, 2, false)),
                ],
            },
            ShapeSetSource {
                name: "coarse",
                bits: 8,
                shapes: vec![("c".into(), deltas(n, 3, false))],
            },
        ];
        let bytes = encode_shapes(n, &sets);
        let lib = ShapeLibrary::parse(&bytes, n).unwrap();
        for src in &sets {
            let set = lib.set(src.name).unwrap();
            for (i, (name, d)) in src.shapes.iter().enumerate() {
                assert_eq!(set.index_of(name), Some(i));
                let got = set.decode(i);
                let tol = set.max_error(i) * 1.001;
                for (a, b) in got.iter().zip(d) {
                    assert!((a - b).amax() <= tol, "{name}: {a:?} vs {b:?}");
                }
            }
        }
        assert!(lib.set("fine").unwrap().stored_positions(0) < n / 5);
        assert_eq!(lib.set("fine").unwrap().stored_positions(1), n);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]
        #[test]
        fn corrupt_bytes_never_panic(cut in 0usize..2000, flip in 0usize..2000, byte in any::<u8>()) {
            let bytes = encode_shapes(100, &[ShapeSetSource { name: "s", bits: 16, shapes: vec![("x".into(), deltas(100, 5, true))] }]);
            let mut b = bytes.clone();
            if flip < b.len() { b[flip] = byte; }
            b.truncate(cut.min(b.len()));
            if let Ok(lib) = ShapeLibrary::parse(&b, 100) {
                for set in &lib.sets {
                    for i in 0..set.len() {
                        prop_assert_eq!(set.decode(i).len(), lib.positions);
                    }
                }
            }
        }
    }
}
