//! Photos as facefit receives them (SPEC §5.2).
//!
//! - [`decode`] turns an uploaded JPEG or PNG (bytes) into a [`LinearRgb`] for the fitting
//!   stages: size limits are checked before anything large is allocated, the EXIF
//!   orientation is applied, 16-bit samples keep their precision and greyscale, alpha and
//!   CMYK inputs are normalised to RGB (with a [`PhotoWarning`] saying so).
//! - [`strip_metadata`] and [`encode_png`] re-encode decoded pixels with no EXIF, GPS, XMP
//!   or ICC data: photos of faces are biometric data, and what facefit stores must not
//!   carry more about the person than the pixels.
//! - [`PhotoMetadata`] is what a photo's EXIF says about its camera: the focal length in
//!   pixels, the orientation, and which camera took it (to decide whether views share a
//!   focal length).
//!
//! Everything here works on bytes in memory; the shell reads and writes the files.

use std::fmt;
use std::io::Cursor;
use std::sync::OnceLock;

use exif::{Exif, In, Tag, Value};
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::PngEncoder;
use image::metadata::Orientation;
use image::{
    ColorType, DynamicImage, ExtendedColorType, ImageDecoder, ImageEncoder, ImageError,
    ImageFormat, ImageReader,
};
use rayon::prelude::*;

/// An RGB image in linear light (not sRGB), f32 per channel, rows top to bottom: what the
/// fitting stages compute with (texture fusion samples and blends in linear light).
#[derive(Debug, Clone, PartialEq)]
pub struct LinearRgb {
    pub width: u32,
    pub height: u32,
    /// `width × height` pixels, row-major.
    pub pixels: Vec<[f32; 3]>,
}

impl LinearRgb {
    /// A `width × height` image of one colour.
    pub fn filled(width: u32, height: u32, colour: [f32; 3]) -> LinearRgb {
        LinearRgb {
            width,
            height,
            pixels: vec![colour; width as usize * height as usize],
        }
    }

    pub fn get(&self, x: u32, y: u32) -> [f32; 3] {
        self.pixels[y as usize * self.width as usize + x as usize]
    }

    /// Decodes 8-bit sRGB samples (`width × height` RGB triples, rows top to bottom) into
    /// linear light with the exact IEC 61966-2-1 curve.
    ///
    /// # Panics
    /// If `srgb.len()` is not `width × height × 3`.
    pub fn from_srgb8(width: u32, height: u32, srgb: &[u8]) -> LinearRgb {
        let expected = width as usize * height as usize * 3;
        assert_eq!(
            srgb.len(),
            expected,
            "a {width}×{height} RGB8 image has {expected} bytes, not {}",
            srgb.len()
        );
        LinearRgb {
            width,
            height,
            pixels: decode_pixels(srgb, srgb8_table()),
        }
    }

    /// The image as 8-bit sRGB (RGB triples, rows top to bottom): each channel clamped to
    /// [0, 1] (NaN as 0), encoded with the exact sRGB curve and rounded to the nearest
    /// code, so [`LinearRgb::from_srgb8`] followed by this gives the bytes back unchanged.
    /// Encoded in parallel, in runs of pixels (a 2048² texture in about half the time).
    pub fn to_srgb8(&self) -> Vec<u8> {
        const RUN: usize = 1 << 16;
        let encoder = Srgb8Encoder::get();
        let mut out = vec![0u8; self.pixels.len() * 3];
        out.par_chunks_mut(3 * RUN)
            .zip(self.pixels.par_chunks(RUN))
            .for_each(|(out, pixels)| {
                for (o, p) in out.chunks_exact_mut(3).zip(pixels) {
                    for (o, &c) in o.iter_mut().zip(p) {
                        *o = encoder.encode(c);
                    }
                }
            });
        out
    }
}

/// How many bits per channel an [`SrgbImage`] keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BitDepth {
    Eight,
    Sixteen,
}

/// An RGB image kept as its sRGB code values, 8 or 16 bits per channel (rows top to
/// bottom), and read in linear light through a table of the exact curve: what a decoded
/// photo is. It holds the same values as the [`LinearRgb`] the codes decode to, in a
/// quarter (8-bit) or half (16-bit) of the memory: five 1600×1200 photos take 29 MB
/// instead of 115 MB while a fit runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SrgbImage {
    width: u32,
    height: u32,
    codes: Codes,
}

/// Interleaved RGB codes, `3 × width × height` of them.
#[derive(Debug, Clone, PartialEq)]
enum Codes {
    Eight(Vec<u8>),
    Sixteen(Vec<u16>),
}

impl SrgbImage {
    /// An image of 8-bit codes (RGB triples, rows top to bottom).
    ///
    /// # Panics
    /// If `codes.len()` is not `width × height × 3`.
    pub fn from_srgb8(width: u32, height: u32, codes: Vec<u8>) -> SrgbImage {
        check_code_count(width, height, codes.len());
        SrgbImage {
            width,
            height,
            codes: Codes::Eight(codes),
        }
    }

    /// An image of 16-bit codes (RGB triples, rows top to bottom).
    ///
    /// # Panics
    /// If `codes.len()` is not `width × height × 3`.
    pub fn from_srgb16(width: u32, height: u32, codes: Vec<u16>) -> SrgbImage {
        check_code_count(width, height, codes.len());
        SrgbImage {
            width,
            height,
            codes: Codes::Sixteen(codes),
        }
    }

    /// Linear light encoded at `depth`, each channel clamped to [0, 1] (NaN as 0) and
    /// rounded to the nearest code: how a rendered image becomes a photo.
    pub fn from_linear(image: &LinearRgb, depth: BitDepth) -> SrgbImage {
        check_pixel_count(image);
        let (w, h) = (image.width, image.height);
        match depth {
            BitDepth::Eight => SrgbImage::from_srgb8(w, h, image.to_srgb8()),
            BitDepth::Sixteen => {
                let codes = image
                    .pixels
                    .iter()
                    .flat_map(|p| p.map(srgb16_code))
                    .collect();
                SrgbImage::from_srgb16(w, h, codes)
            }
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn depth(&self) -> BitDepth {
        match self.codes {
            Codes::Eight(_) => BitDepth::Eight,
            Codes::Sixteen(_) => BitDepth::Sixteen,
        }
    }

    /// Linear light at pixel `(x, y)`.
    ///
    /// # Panics
    /// If the pixel is outside the image.
    pub fn get(&self, x: u32, y: u32) -> [f32; 3] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) is outside"
        );
        let i = y as usize * self.width as usize + x as usize;
        match &self.codes {
            Codes::Eight(codes) => decode_pixel(codes, srgb8_table(), i),
            Codes::Sixteen(codes) => decode_pixel(codes, srgb16_table(), i),
        }
    }

    /// Linear light at pixel coordinates `x` (bilinear; pixel centres at +0.5, clamped
    /// to the edge; a NaN coordinate reads as the first row or column). The codes are
    /// decoded before they are interpolated: the result is that of interpolating the
    /// [`LinearRgb`] of [`SrgbImage::to_linear`]. For many lookups,
    /// [`SrgbImage::sampler`] once and [`Sampler::bilinear`] for each.
    ///
    /// # Panics
    /// If the image has no pixels.
    pub fn bilinear(&self, x: [f32; 2]) -> [f32; 3] {
        self.sampler().bilinear(x)
    }

    /// The image ready for bilinear lookups ([`Sampler::bilinear`]).
    ///
    /// # Panics
    /// If the image has no pixels.
    pub fn sampler(&self) -> Sampler<'_> {
        assert!(
            self.width > 0 && self.height > 0,
            "an empty image has no pixels to sample"
        );
        let codes = match &self.codes {
            Codes::Eight(codes) => SamplerCodes::Eight(codes, srgb8_table()),
            Codes::Sixteen(codes) => SamplerCodes::Sixteen(codes, srgb16_table()),
        };
        Sampler {
            codes,
            width: self.width as usize,
            height: self.height as usize,
            x_max: (self.width - 1) as f32,
            y_max: (self.height - 1) as f32,
        }
    }

    /// Mixes linear `colour` into pixel `(x, y)` with weight `alpha`, in linear light:
    /// the pixel becomes the code nearest to `p + (colour − p)·alpha` of its linear value
    /// `p` (as [`LinearRgb::to_srgb8`] rounds; 16-bit codes likewise at 16 bits). Drawing
    /// on a photo's own codes so needs no linear copy of the whole photo.
    ///
    /// # Panics
    /// If the pixel is outside the image.
    pub fn blend(&mut self, x: u32, y: u32, colour: [f32; 3], alpha: f32) {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) is outside"
        );
        let i = 3 * (y as usize * self.width as usize + x as usize);
        let mix = |p: f32, c: f32| p + (c - p) * alpha;
        match &mut self.codes {
            Codes::Eight(codes) => {
                let (table, encoder) = (srgb8_table(), Srgb8Encoder::get());
                for (code, c) in codes[i..i + 3].iter_mut().zip(colour) {
                    *code = encoder.encode(mix(table[usize::from(*code)], c));
                }
            }
            Codes::Sixteen(codes) => {
                let table = srgb16_table();
                for (code, c) in codes[i..i + 3].iter_mut().zip(colour) {
                    *code = srgb16_code(mix(table[usize::from(*code)], c));
                }
            }
        }
    }

    /// The image in linear light.
    pub fn to_linear(&self) -> LinearRgb {
        let pixels = match &self.codes {
            Codes::Eight(codes) => decode_pixels(codes, srgb8_table()),
            Codes::Sixteen(codes) => decode_pixels(codes, srgb16_table()),
        };
        LinearRgb {
            width: self.width,
            height: self.height,
            pixels,
        }
    }

    /// The image as 8-bit sRGB (RGB triples, rows top to bottom): 8-bit codes as they
    /// are, 16-bit ones through linear light as [`LinearRgb::to_srgb8`] encodes them.
    pub fn to_srgb8(&self) -> Vec<u8> {
        match &self.codes {
            Codes::Eight(codes) => codes.clone(),
            Codes::Sixteen(_) => self.to_linear().to_srgb8(),
        }
    }
}

fn check_code_count(width: u32, height: u32, len: usize) {
    let expected = width as usize * height as usize * 3;
    assert_eq!(
        len, expected,
        "a {width}×{height} RGB image has {expected} codes, not {len}"
    );
}

/// Pixel `i` of interleaved RGB `codes`, in linear light through `table`.
fn decode_pixel<C: Copy + Into<usize>>(codes: &[C], table: &[f32], i: usize) -> [f32; 3] {
    let p = &codes[3 * i..3 * i + 3];
    [table[p[0].into()], table[p[1].into()], table[p[2].into()]]
}

/// Every pixel of interleaved RGB `codes`, as [`decode_pixel`].
fn decode_pixels<C: Copy + Into<usize>>(codes: &[C], table: &[f32]) -> Vec<[f32; 3]> {
    (0..codes.len() / 3)
        .map(|i| decode_pixel(codes, table, i))
        .collect()
}

/// The camera facts a photo's EXIF gives (each optional).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PhotoMetadata {
    /// EXIF orientation 1–8 (1: as stored).
    pub orientation: Option<u16>,
    /// Lens focal length, mm.
    pub focal_mm: Option<f64>,
    /// 35 mm-equivalent focal length, mm.
    pub focal_35mm: Option<f64>,
    /// Sensor pixels per mm along x and y in the image as the camera stored it
    /// (FocalPlaneX/YResolution in their unit), with the width it refers to.
    pub focal_plane_px_per_mm: Option<(f64, f64)>,
    /// PixelXDimension × PixelYDimension as recorded.
    pub recorded_size: Option<(u32, u32)>,
    pub make: Option<String>,
    pub model: Option<String>,
}

impl PhotoMetadata {
    /// Reads the EXIF block of a JPEG, PNG, WebP, HEIF or TIFF file. A photo without
    /// EXIF (or with an unreadable one) gives empty metadata: the solve then estimates.
    pub fn read(bytes: &[u8]) -> PhotoMetadata {
        let mut cursor = std::io::Cursor::new(bytes);
        match exif::Reader::new().read_from_container(&mut cursor) {
            Ok(exif) => PhotoMetadata::from_exif(&exif),
            Err(_) => PhotoMetadata::default(),
        }
    }

    fn from_exif(exif: &Exif) -> PhotoMetadata {
        let rational = |tag: Tag| -> Option<f64> {
            match &exif.get_field(tag, In::PRIMARY)?.value {
                Value::Rational(v) => v.first().map(|r| r.to_f64()),
                other => other.get_uint(0).map(f64::from),
            }
            .filter(|x| x.is_finite() && *x > 0.0)
        };
        let uint = |tag: Tag| exif.get_field(tag, In::PRIMARY)?.value.get_uint(0);
        let text = |tag: Tag| match &exif.get_field(tag, In::PRIMARY)?.value {
            Value::Ascii(parts) => parts.first().map(|b| {
                String::from_utf8_lossy(b)
                    .trim_end_matches('\0')
                    .trim()
                    .to_string()
            }),
            _ => None,
        };
        // FocalPlaneResolutionUnit: 2 inch (the default), 3 cm, 4 mm, 5 µm.
        let per_mm = match uint(Tag::FocalPlaneResolutionUnit).unwrap_or(2) {
            3 => 0.1,
            4 => 1.0,
            5 => 1000.0,
            _ => 1.0 / 25.4,
        };
        let plane = rational(Tag::FocalPlaneXResolution)
            .zip(rational(Tag::FocalPlaneYResolution))
            .map(|(x, y)| (x * per_mm, y * per_mm));
        PhotoMetadata {
            orientation: uint(Tag::Orientation)
                .and_then(|o| u16::try_from(o).ok())
                .filter(|o| (1..=8).contains(o)),
            focal_mm: rational(Tag::FocalLength),
            focal_35mm: uint(Tag::FocalLengthIn35mmFilm)
                .map(f64::from)
                .filter(|f| *f > 0.0),
            focal_plane_px_per_mm: plane,
            recorded_size: uint(Tag::PixelXDimension).zip(uint(Tag::PixelYDimension)),
            make: text(Tag::Make).filter(|s| !s.is_empty()),
            model: text(Tag::Model).filter(|s| !s.is_empty()),
        }
    }

    /// Focal length in pixels of the image as decoded (`width` × `height` after EXIF
    /// orientation). Preferred: lens focal length × sensor resolution (exact when the
    /// camera records it), scaled if the image was resized since; then the 35 mm
    /// equivalent on the diagonal. `None` when the photo does not say.
    pub fn focal_px(&self, width: u32, height: u32) -> Option<f64> {
        let swapped = self.orientation.is_some_and(|o| o >= 5);
        let (stored_w, stored_h) = if swapped {
            (height, width)
        } else {
            (width, height)
        };
        if let (Some(f), Some((px_per_mm, _))) = (self.focal_mm, self.focal_plane_px_per_mm) {
            let recorded_w = self.recorded_size.map_or(stored_w, |(w, _)| w);
            if recorded_w > 0 {
                let scale = f64::from(stored_w) / f64::from(recorded_w);
                let f_px = f * px_per_mm * scale;
                if f_px.is_finite() && f_px > 0.0 {
                    return Some(f_px);
                }
            }
        }
        self.focal_35mm
            .map(|f35| crate::camera::focal_from_35mm(f35, stored_w, stored_h))
    }

    /// Whether two photos come from one camera at one zoom: same make, model and focal
    /// length (so the solve may share one focal length between them).
    pub fn same_camera(&self, other: &PhotoMetadata) -> bool {
        self.make.is_some()
            && self.model.is_some()
            && self.make == other.make
            && self.model == other.model
            && self.focal_mm.is_some()
            && self.focal_mm == other.focal_mm
    }
}

/// The sRGB decoding curve (IEC 61966-2-1): an encoded value in [0, 1] to linear light.
/// Exact piecewise form: `c / 12.92` up to 0.04045, `((c + 0.055) / 1.055)^2.4` above.
/// Values outside [0, 1] follow the same pieces (no clamping).
pub fn srgb_to_linear(c: f32) -> f32 {
    srgb_to_linear_f64(f64::from(c)) as f32
}

/// The sRGB encoding curve (IEC 61966-2-1): linear light in [0, 1] to an encoded value.
/// Exact piecewise form: `12.92 c` up to 0.0031308, `1.055 c^(1/2.4) − 0.055` above.
/// Values outside [0, 1] follow the same pieces (no clamping).
pub fn linear_to_srgb(c: f32) -> f32 {
    let c = f64::from(c);
    let encoded = if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    encoded as f32
}

fn srgb_to_linear_f64(c: f64) -> f64 {
    if c <= 0.040_45 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// The nearest 16-bit sRGB code of linear `c` clamped to [0, 1] (NaN as 0).
fn srgb16_code(c: f32) -> u16 {
    let c = if c.is_nan() { 0.0 } else { c.clamp(0.0, 1.0) };
    (linear_to_srgb(c) * 65535.0).round() as u16
}

/// A non-empty [`SrgbImage`] with what every bilinear lookup needs resolved once: its
/// decoding table and the clamp limits ([`SrgbImage::sampler`]).
#[derive(Debug, Clone, Copy)]
pub struct Sampler<'a> {
    codes: SamplerCodes<'a>,
    width: usize,
    height: usize,
    /// The largest pixel coordinates, `width − 1` and `height − 1`.
    x_max: f32,
    y_max: f32,
}

#[derive(Debug, Clone, Copy)]
enum SamplerCodes<'a> {
    Eight(&'a [u8], &'static [f32; 256]),
    Sixteen(&'a [u16], &'static [f32; 65536]),
}

impl Sampler<'_> {
    /// Linear light at pixel coordinates `x`, as [`SrgbImage::bilinear`].
    #[inline]
    pub fn bilinear(&self, x: [f32; 2]) -> [f32; 3] {
        match self.codes {
            SamplerCodes::Eight(codes, table) => self.bilinear_in(codes, table, x),
            SamplerCodes::Sixteen(codes, table) => self.bilinear_in(codes, table, x),
        }
    }

    /// [`Sampler::bilinear`] on `codes`, decoded through `table` (one entry per code, so
    /// a code never indexes past it).
    #[inline]
    fn bilinear_in<C: Copy + Into<usize>, const N: usize>(
        &self,
        codes: &[C],
        table: &[f32; N],
        x: [f32; 2],
    ) -> [f32; 3] {
        // `max` before `min`: both return the other operand for NaN, so the coordinates
        // end up in [0, w − 1] and [0, h − 1] whatever `x` is.
        let fx = (x[0] - 0.5).max(0.0).min(self.x_max);
        let fy = (x[1] - 0.5).max(0.0).min(self.y_max);
        // SAFETY: finite and in [0, w − 1] or [0, h − 1] as rounded to f32 (just above),
        // at most 2³², so the truncation (= floor) fits a u64. Unchecked, the cast is one
        // instruction instead of a saturating sequence.
        let (x0, y0) = unsafe { (fx.to_int_unchecked::<u64>(), fy.to_int_unchecked::<u64>()) };
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let (x0, y0) = (x0 as usize, y0 as usize);
        // The four pixels as offsets from the first: the next column and row, or the
        // same at the last.
        let right = 3 * usize::from(x0 + 1 < self.width);
        let down = 3 * self.width * usize::from(y0 + 1 < self.height);
        let quad = &codes[3 * (y0 * self.width + x0)..][..down + right + 3];
        let px = |i: usize| {
            let p = &quad[i..i + 3];
            [table[p[0].into()], table[p[1].into()], table[p[2].into()]]
        };
        let (a, b, c, d) = (px(0), px(right), px(down), px(down + right));
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * tx;
            let bottom = c[k] + (d[k] - c[k]) * tx;
            top + (bottom - top) * ty
        })
    }
}

/// Linear light of every 8-bit sRGB code.
fn srgb8_table() -> &'static [f32; 256] {
    static TABLE: OnceLock<[f32; 256]> = OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(|i| srgb_to_linear_f64(i as f64 / 255.0) as f32))
}

/// Linear light of every 16-bit sRGB code (256 KiB, built on first use).
fn srgb16_table() -> &'static [f32; 65536] {
    static TABLE: OnceLock<Box<[f32; 65536]>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let table: Box<[f32]> = (0..=u16::MAX)
            .map(|i| srgb_to_linear_f64(f64::from(i) / 65535.0) as f32)
            .collect();
        table.try_into().expect("one entry per 16-bit code")
    })
}

/// The exact 8-bit sRGB encoder of linear values: code `k` is the number of thresholds
/// `≤ c`, where `thresholds[k − 1]` is the linear image of the midpoint between codes
/// `k − 1` and `k`. Instead of a binary search over the thresholds (eight unpredictable
/// branches, most of the time of encoding a texture), the value's own bit pattern
/// finds its place: the non-negative floats below 1 fall into buckets of equal top
/// bits (`bits >> BUCKET_SHIFT`, a relative width of 2⁻⁷ = 0.8%), and no bucket holds
/// more than one threshold (the thresholds are at least 0.9% apart, relatively), so the
/// code of a bucket's smallest value plus one comparison gives the same code the search
/// would.
struct Srgb8Encoder {
    thresholds: [f32; 255],
    /// Per bucket, the code of its smallest value.
    start: Vec<u8>,
}

/// Buckets of floats sharing the sign, exponent and top 7 mantissa bits.
const BUCKET_SHIFT: u32 = 16;

impl Srgb8Encoder {
    fn get() -> &'static Srgb8Encoder {
        static ENCODER: OnceLock<Srgb8Encoder> = OnceLock::new();
        ENCODER.get_or_init(|| {
            let thresholds: [f32; 255] =
                std::array::from_fn(|i| srgb_to_linear_f64((i as f64 + 0.5) / 255.0) as f32);
            let count = |c: f32| searched_code(&thresholds, c);
            let buckets = 1.0f32.to_bits() >> BUCKET_SHIFT;
            let start = (0..buckets)
                .map(|b| {
                    let lo = f32::from_bits(b << BUCKET_SHIFT);
                    let hi = f32::from_bits(((b + 1) << BUCKET_SHIFT) - 1);
                    debug_assert!(
                        count(hi) - count(lo) <= 1,
                        "bucket {b} holds two thresholds"
                    );
                    count(lo) as u8 // at most 255 thresholds
                })
                .collect();
            Srgb8Encoder { thresholds, start }
        })
    }

    /// The nearest 8-bit code of linear `c` clamped to [0, 1] (NaN as 0).
    fn encode(&self, c: f32) -> u8 {
        let bits = c.to_bits();
        match self.start.get((bits >> BUCKET_SHIFT) as usize) {
            Some(&k) => {
                let above = self.thresholds.get(usize::from(k)).is_some_and(|&t| c >= t);
                k + u8::from(above)
            }
            // 1 and above, +∞, negative values (the sign bit set) and NaN.
            None => {
                if c >= 1.0 {
                    255
                } else {
                    0
                }
            }
        }
    }

    /// The reference: a search over the thresholds.
    #[cfg(test)]
    fn search(&self, c: f32) -> u8 {
        searched_code(&self.thresholds, c) as u8
    }
}

/// How many of the thresholds are `≤ c`: the code of `c` (NaN compares false everywhere,
/// so it lands on code 0, like negative values).
fn searched_code(thresholds: &[f32; 255], c: f32) -> usize {
    thresholds.partition_point(|&t| t <= c)
}

/// How big an uploaded photo may be. Checked before the pixels are decoded, so a small
/// file claiming a huge image (a decompression bomb) costs nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PhotoLimits {
    /// File size in bytes (default 40 MiB).
    pub max_bytes: usize,
    /// Width × height (default 50 megapixels).
    pub max_pixels: u64,
    /// Longest side in pixels (default 12 000).
    pub max_side: u32,
}

impl Default for PhotoLimits {
    fn default() -> PhotoLimits {
        PhotoLimits {
            max_bytes: 40 * 1024 * 1024,
            max_pixels: 50_000_000,
            max_side: 12_000,
        }
    }
}

impl PhotoLimits {
    /// The most memory the decoder may ask for: the largest allowed image at 16-bit RGBA.
    fn decoder_allocation(&self) -> u64 {
        self.max_pixels.saturating_mul(8)
    }
}

/// The file formats facefit accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PhotoFormat {
    Jpeg,
    Png,
}

impl PhotoFormat {
    /// The media type, as an HTTP response declares it.
    pub fn mime_type(self) -> &'static str {
        match self {
            PhotoFormat::Jpeg => "image/jpeg",
            PhotoFormat::Png => "image/png",
        }
    }

    fn image_format(self) -> ImageFormat {
        match self {
            PhotoFormat::Jpeg => ImageFormat::Jpeg,
            PhotoFormat::Png => ImageFormat::Png,
        }
    }
}

impl fmt::Display for PhotoFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PhotoFormat::Jpeg => "JPEG",
            PhotoFormat::Png => "PNG",
        })
    }
}

/// Something about a photo that was decoded anyway but that the person uploading it may
/// want to know (it can affect the fit or the texture).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PhotoWarning {
    /// 16 bits per channel: decoded at full precision.
    SixteenBit,
    /// No colour: the grey level was copied to red, green and blue.
    Greyscale,
    /// A CMYK or YCCK JPEG, converted to RGB by the decoder without colour management.
    Cmyk,
    /// The EXIF orientation (2–8) was applied to the pixels.
    Rotated { orientation: u16 },
    /// An alpha channel, which was dropped (not composited).
    HasAlpha,
    /// An embedded colour profile that does not name itself sRGB: ignored, the pixels are
    /// read as sRGB.
    NonSrgbProfile,
}

impl fmt::Display for PhotoWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PhotoWarning::SixteenBit => {
                f.write_str("The photo has 16 bits per channel; it was decoded at full precision.")
            }
            PhotoWarning::Greyscale => f.write_str(
                "The photo is greyscale, so the head's texture will have no colour; \
                 upload a colour photo for a coloured texture.",
            ),
            PhotoWarning::Cmyk => f.write_str(
                "The photo is a CMYK JPEG (a print colour model); it was converted to RGB \
                 without colour management, so colours may be off. Export it as an RGB \
                 JPEG for faithful colours.",
            ),
            PhotoWarning::Rotated { orientation } => write!(
                f,
                "The photo's EXIF orientation {orientation} was applied: its pixels were {} \
                 to display upright.",
                orientation_description(*orientation)
            ),
            PhotoWarning::HasAlpha => f.write_str(
                "The photo has a transparency (alpha) channel; it was ignored, so \
                 transparent areas show whatever colour is stored under them.",
            ),
            PhotoWarning::NonSrgbProfile => f.write_str(
                "The photo embeds a colour profile other than sRGB (for example Display \
                 P3 or Adobe RGB); it was read as sRGB, so colours may be slightly off.",
            ),
        }
    }
}

fn orientation_description(orientation: u16) -> &'static str {
    match orientation {
        2 => "mirrored left to right",
        3 => "rotated by 180°",
        4 => "mirrored top to bottom",
        5 => "rotated 90° clockwise and mirrored left to right",
        6 => "rotated 90° clockwise",
        7 => "rotated 90° counter-clockwise and mirrored left to right",
        8 => "rotated 90° counter-clockwise",
        _ => "left as stored",
    }
}

/// Why a photo was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PhotoError {
    #[error("the photo is empty (0 bytes); upload the image file itself")]
    Empty,
    #[error(
        "the photo is {} ({bytes} bytes), more than the limit of {}; \
         upload a smaller or more compressed file",
        size_text(*bytes),
        size_text(*max)
    )]
    TooLarge { bytes: usize, max: usize },
    #[error(
        "the photo is {width}×{height} = {} pixels, more than the limit of {max} pixels; \
         downscale it and upload it again",
        u64::from(*width) * u64::from(*height)
    )]
    TooManyPixels { width: u32, height: u32, max: u64 },
    #[error(
        "the photo is {width}×{height} pixels; neither side may exceed {max} pixels, \
         so downscale it and upload it again"
    )]
    SideTooLong { width: u32, height: u32, max: u32 },
    #[error("the photo's header says it is {width}×{height} pixels: it has no pixels to use")]
    NoPixels { width: u32, height: u32 },
    #[error(
        "the file is not a JPEG or PNG photo{}; convert it to JPEG or PNG and upload it again",
        match detected { Some(name) => format!(" (it looks like {name})"), None => String::new() }
    )]
    UnsupportedFormat {
        /// What the file looks like instead, when recognisable ("HEIC", "WebP", …).
        detected: Option<String>,
    },
    #[error(
        "the {format} photo uses a feature facefit cannot decode ({message}); \
         re-save it as a standard 8-bit JPEG or PNG"
    )]
    UnsupportedFeature {
        format: PhotoFormat,
        message: String,
    },
    /// The file is damaged or truncated; the decoder's own message.
    #[error("the photo is damaged or incomplete ({0}); upload the original file again")]
    Corrupt(String),
    #[error(
        "decoding the photo would need more memory than facefit allows ({0}); \
         downscale it and upload it again"
    )]
    DecoderLimit(String),
    /// Re-encoding decoded pixels failed (a facefit bug rather than a problem with the photo).
    #[error("could not re-encode the photo: {0}")]
    Encode(String),
}

/// A file size as people read it: bytes below 1 MiB, MiB with one decimal above.
fn size_text(bytes: usize) -> String {
    const MIB: usize = 1024 * 1024;
    if bytes < MIB {
        format!("{bytes} bytes")
    } else {
        format!("{:.1} MiB", bytes as f64 / MIB as f64)
    }
}

impl PhotoError {
    fn from_decoder(error: ImageError, format: PhotoFormat) -> PhotoError {
        match error {
            ImageError::Unsupported(e) => PhotoError::UnsupportedFeature {
                format,
                message: e.to_string(),
            },
            ImageError::Limits(e) => PhotoError::DecoderLimit(e.to_string()),
            ImageError::IoError(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                PhotoError::Corrupt(format!("the {format} data ends early: {e}"))
            }
            other => PhotoError::Corrupt(other.to_string()),
        }
    }
}

/// A decoded photo, ready for the fitting stages.
#[derive(Debug, Clone, PartialEq)]
pub struct Photo {
    /// The pixels as the file's sRGB codes (8-bit, or 16-bit for a 16-bit PNG), upright
    /// (EXIF orientation applied: for orientations 5–8 width and height are those of the
    /// stored image swapped).
    pub image: SrgbImage,
    /// The EXIF camera facts; `orientation` is the one that was applied.
    pub metadata: PhotoMetadata,
    pub format: PhotoFormat,
    pub warnings: Vec<PhotoWarning>,
}

/// Decodes an uploaded JPEG or PNG.
///
/// Checked in order, before the pixel buffer is allocated: the file size, the format, then
/// the dimensions the header claims (against `limits` and, as a second guard, the image
/// decoder's own limits). The EXIF orientation is applied, 16-bit samples stay 16-bit,
/// greyscale is copied to RGB, alpha is dropped and CMYK
/// JPEGs arrive as RGB (the JPEG decoder converts them); each of these adds a warning.
/// Damaged or truncated files give [`PhotoError::Corrupt`], never a panic.
pub fn decode(bytes: &[u8], limits: &PhotoLimits) -> Result<Photo, PhotoError> {
    let upright = decode_upright(bytes, limits)?;
    Ok(Photo {
        image: to_codes(upright.image),
        metadata: upright.metadata,
        format: upright.format,
        warnings: upright.warnings,
    })
}

/// Why [`decode_many`] stopped, at the photo of index `at`.
#[derive(Debug)]
pub enum ManyError<E> {
    /// `read` failed.
    Read { at: usize, error: E },
    /// The photo is refused.
    Decode { at: usize, error: PhotoError },
}

/// Decodes `count` photos whose bytes `read(i)` returns, into a photo per index in order;
/// on failure, the first photo at fault in that order (as decoding them one after
/// another would).
///
/// The photos are read one after another and decoded in parallel, in groups of
/// consecutive photos whose pixels (by their headers) add up to at most what one photo
/// may have (`limits.max_pixels`): the decoders together never hold more than one photo
/// of the largest size allowed would, and a group's bytes are dropped once it is
/// decoded. A header that does not read, or a file over `limits.max_bytes`, counts as
/// the largest photo: it is decoded alone, and the decoder says what is wrong. Every
/// photo counts as at least one pixel.
pub fn decode_many<E>(
    count: usize,
    limits: &PhotoLimits,
    mut read: impl FnMut(usize) -> Result<Vec<u8>, E>,
) -> Result<Vec<Photo>, ManyError<E>> {
    let mut photos = Vec::with_capacity(count);
    let mut group: Vec<Vec<u8>> = Vec::new();
    let mut group_pixels = 0u64;
    let decode_group = |group: &mut Vec<Vec<u8>>, photos: &mut Vec<Photo>| {
        let decoded: Vec<_> = group
            .par_iter()
            .map(|bytes| decode(bytes, limits))
            .collect();
        group.clear();
        for photo in decoded {
            let at = photos.len();
            photos.push(photo.map_err(|error| ManyError::Decode { at, error })?);
        }
        Ok(())
    };
    for at in 0..count {
        let bytes = match read(at) {
            Ok(bytes) => bytes,
            Err(error) => {
                // An earlier photo's fault comes first.
                decode_group(&mut group, &mut photos)?;
                return Err(ManyError::Read { at, error });
            }
        };
        let header = (bytes.len() <= limits.max_bytes).then(|| dimensions(&bytes));
        let pixels = header
            .flatten()
            .map_or(u64::MAX, |(w, h)| u64::from(w) * u64::from(h))
            .clamp(1, limits.max_pixels.max(1));
        if group_pixels.saturating_add(pixels) > limits.max_pixels {
            decode_group(&mut group, &mut photos)?;
            group_pixels = 0;
        }
        group.push(bytes);
        group_pixels = group_pixels.saturating_add(pixels);
    }
    decode_group(&mut group, &mut photos)?;
    Ok(photos)
}

/// A photo's width and height as its header states them (before EXIF orientation), read
/// without decoding the pixels (the JPEG reader copies the file first, so call it on a
/// file within the size limit); `None` if the format or header is not one [`decode`]
/// reads.
pub fn dimensions(bytes: &[u8]) -> Option<(u32, u32)> {
    let format = sniff_format(bytes).ok()?;
    ImageReader::with_format(Cursor::new(bytes), format.image_format())
        .into_dimensions()
        .ok()
}

/// Re-encodes decoded pixels as an 8-bit RGB PNG: lossless for 8-bit content and with no
/// chunks besides IHDR, IDAT and IEND (no text, EXIF, ICC, gamma or time). What the service
/// stores.
///
/// # Panics
/// If the image has no pixels (a zero width or height) or `pixels.len()` is not
/// `width × height`.
pub fn encode_png(image: &LinearRgb) -> Vec<u8> {
    check_pixel_count(image);
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(
            &image.to_srgb8(),
            image.width,
            image.height,
            ExtendedColorType::Rgb8,
        )
        .expect("a non-empty RGB8 image always encodes as PNG");
    out
}

fn check_pixel_count(image: &LinearRgb) {
    assert_eq!(
        image.pixels.len(),
        image.width as usize * image.height as usize,
        "{} pixels for a {}×{} image",
        image.pixels.len(),
        image.width,
        image.height
    );
}

/// Encodes as a baseline sRGB JPEG of `quality` (1–100, clamped) with no metadata
/// segments (no EXIF, no ICC).
///
/// # Panics
/// As [`encode_png`].
pub fn encode_jpeg(image: &LinearRgb, quality: u8) -> Vec<u8> {
    check_pixel_count(image);
    encode_rgb8_jpeg(&image.to_srgb8(), image.width, image.height, quality)
        .expect("a non-empty RGB8 image within JPEG's 65535-pixel sides always encodes")
}

/// [`encode_jpeg`] of an image kept as sRGB codes: 8-bit codes are encoded as they are.
///
/// # Panics
/// As [`encode_jpeg`].
pub fn encode_jpeg_srgb(image: &SrgbImage, quality: u8) -> Vec<u8> {
    let converted;
    let rgb: &[u8] = match &image.codes {
        Codes::Eight(codes) => codes,
        Codes::Sixteen(_) => {
            converted = image.to_srgb8();
            &converted
        }
    };
    encode_rgb8_jpeg(rgb, image.width, image.height, quality)
        .expect("a non-empty RGB8 image within JPEG's 65535-pixel sides always encodes")
}

/// Baseline JPEG of 8-bit sRGB pixels with jpeg-encoder (4:2:0 chroma, no metadata).
fn encode_rgb8_jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Result<Vec<u8>, String> {
    let (w, h) = (
        u16::try_from(width).map_err(|_| format!("width {width} exceeds 65535"))?,
        u16::try_from(height).map_err(|_| format!("height {height} exceeds 65535"))?,
    );
    let mut out = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
    encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
    encoder
        .encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// A sanitised copy of an uploaded photo in which no EXIF (GPS, camera serial, time), XMP,
/// IPTC or ICC data survives. An upright JPEG keeps its compressed data byte for byte
/// (only metadata segments are dropped); a rotated JPEG is re-encoded from its upright
/// pixels (quality 92); a PNG is re-encoded losslessly with its own sample format
/// (16-bit, greyscale and alpha are kept). The copy needs no orientation tag: its pixels
/// are upright.
pub fn strip_metadata(bytes: &[u8], limits: &PhotoLimits) -> Result<Vec<u8>, PhotoError> {
    sanitise(bytes, limits).map(|s| s.bytes)
}

/// What [`sanitise`] makes of an upload: the clean copy, and the facts read from the
/// original before its metadata was dropped.
#[derive(Debug, Clone, PartialEq)]
pub struct Sanitised {
    /// The re-encoded photo (as [`strip_metadata`]).
    pub bytes: Vec<u8>,
    pub format: PhotoFormat,
    /// Upright size (orientation applied).
    pub width: u32,
    pub height: u32,
    /// The original's EXIF camera facts (focal length, orientation that was applied).
    pub metadata: PhotoMetadata,
    pub warnings: Vec<PhotoWarning>,
}

/// Checks and decodes an upload, as [`decode`], and returns a copy without metadata, as
/// [`strip_metadata`]; what a service stores in place of the upload. An upright JPEG
/// (no EXIF orientation, or 1; not CMYK) is copied losslessly with its metadata segments dropped
/// ([`strip_jpeg_segments`]); other photos are re-encoded from their upright pixels.
pub fn sanitise(bytes: &[u8], limits: &PhotoLimits) -> Result<Sanitised, PhotoError> {
    let upright = decode_upright(bytes, limits)?;
    let sanitised = |bytes: Vec<u8>, upright: Upright| Sanitised {
        bytes,
        format: upright.format,
        width: upright.image.width(),
        height: upright.image.height(),
        metadata: upright.metadata,
        warnings: upright.warnings,
    };
    // CMYK JPEGs are re-encoded as RGB too, so a viewer shows the colours the fit saw.
    if upright.format == PhotoFormat::Jpeg
        && matches!(upright.metadata.orientation, None | Some(1))
        && !upright.warnings.contains(&PhotoWarning::Cmyk)
        && let Some(clean) = strip_jpeg_segments(bytes)
    {
        return Ok(sanitised(clean, upright));
    }
    let mut out = Vec::new();
    let written = match upright.format {
        PhotoFormat::Png => upright.image.write_with_encoder(PngEncoder::new(&mut out)),
        PhotoFormat::Jpeg => upright
            .image
            .write_with_encoder(JpegEncoder::new_with_quality(&mut out, 92)),
    };
    written.map_err(|e| PhotoError::Encode(e.to_string()))?;
    Ok(sanitised(out, upright))
}

/// A JPEG with every metadata segment dropped and everything else copied byte for byte:
/// APP1–APP13 and APP15 (EXIF, XMP, ICC, MPF, IPTC/Photoshop, vendor data) and comments
/// go, as does anything after the end-of-image marker; APP0 (JFIF: density only) and
/// APP14 (Adobe: the colour transform the decoder needs) stay. `None` if the marker
/// structure is not the one `jpeg_is_complete` accepts.
pub fn strip_jpeg_segments(b: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(b.len());
    let complete = walk_jpeg(b, |marker, bytes| {
        if !matches!(marker, Some(0xE1..=0xED | 0xEF | 0xFE)) {
            out.extend_from_slice(bytes);
        }
    });
    complete.then_some(out)
}

/// A decoded photo in the file's own sample format, orientation applied.
struct Upright {
    image: DynamicImage,
    format: PhotoFormat,
    metadata: PhotoMetadata,
    warnings: Vec<PhotoWarning>,
}

fn decode_upright(bytes: &[u8], limits: &PhotoLimits) -> Result<Upright, PhotoError> {
    if bytes.is_empty() {
        return Err(PhotoError::Empty);
    }
    if bytes.len() > limits.max_bytes {
        return Err(PhotoError::TooLarge {
            bytes: bytes.len(),
            max: limits.max_bytes,
        });
    }
    let format = sniff_format(bytes)?;
    if format == PhotoFormat::Jpeg && !jpeg_is_complete(bytes) {
        // The JPEG decoder pads a truncated scan with grey rather than failing.
        return Err(PhotoError::Corrupt(
            "the JPEG data ends before its end-of-image marker: the file is truncated".into(),
        ));
    }
    let fail = |e: ImageError| PhotoError::from_decoder(e, format);

    // The reader's allocation limit reaches the PNG decoder's own buffers (rows, colour
    // profile, text); the side limits are set once the header has been read, so an
    // oversized photo is refused with its dimensions rather than a generic limit error.
    let mut decoder_limits = image::Limits::default();
    decoder_limits.max_image_width = None;
    decoder_limits.max_image_height = None;
    decoder_limits.max_alloc = Some(limits.decoder_allocation());
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format.image_format());
    reader.limits(decoder_limits.clone());
    let mut decoder = reader.into_decoder().map_err(fail)?;

    let (width, height) = decoder.dimensions();
    check_dimensions(width, height, limits)?;
    decoder_limits.max_image_width = Some(limits.max_side);
    decoder_limits.max_image_height = Some(limits.max_side);
    decoder.set_limits(decoder_limits).map_err(fail)?;
    // `from_decoder` allocates `total_bytes` without consulting `max_alloc`: check it here.
    if decoder.total_bytes() > limits.decoder_allocation() {
        return Err(PhotoError::TooManyPixels {
            width,
            height,
            max: limits.max_pixels,
        });
    }

    let mut warnings = Vec::new();
    let colour = decoder.color_type();
    if matches!(
        colour,
        ColorType::L16 | ColorType::La16 | ColorType::Rgb16 | ColorType::Rgba16
    ) {
        warnings.push(PhotoWarning::SixteenBit);
    }
    if matches!(
        colour,
        ColorType::L8 | ColorType::La8 | ColorType::L16 | ColorType::La16
    ) {
        warnings.push(PhotoWarning::Greyscale);
    }
    if colour.has_alpha() {
        warnings.push(PhotoWarning::HasAlpha);
    }
    if format == PhotoFormat::Jpeg && jpeg_component_count(bytes) == Some(4) {
        warnings.push(PhotoWarning::Cmyk);
    }
    if let Ok(Some(profile)) = decoder.icc_profile()
        && !names_srgb(&profile)
    {
        warnings.push(PhotoWarning::NonSrgbProfile);
    }

    // One orientation for the pixels and for the metadata (whose `focal_px` depends on
    // it): kamadak-exif's reading, or the decoder's when kamadak-exif found none.
    let mut metadata = PhotoMetadata::read(bytes);
    if metadata.orientation.is_none() {
        metadata.orientation = decoder
            .orientation()
            .ok()
            .map(|o| u16::from(o.to_exif()))
            .filter(|&o| o != 1);
    }
    let orientation = metadata.orientation.unwrap_or(1);

    let mut image = DynamicImage::from_decoder(decoder).map_err(fail)?;
    if let Some(transform) = u8::try_from(orientation)
        .ok()
        .and_then(Orientation::from_exif)
        .filter(|&t| t != Orientation::NoTransforms)
    {
        image.apply_orientation(transform);
        warnings.push(PhotoWarning::Rotated { orientation });
    }
    Ok(Upright {
        image,
        format,
        metadata,
        warnings,
    })
}

/// Whether a JPEG's marker structure runs from SOI to an EOI (see [`walk_jpeg`]).
fn jpeg_is_complete(b: &[u8]) -> bool {
    walk_jpeg(b, |_, _| {})
}

/// Walks a JPEG's marker structure from SOI to EOI, handing each piece to `piece` in
/// order: `(Some(marker), segment)` for SOI, EOI, restart markers and every segment
/// (marker, length and payload), `(None, data)` for a scan's entropy-coded data (stuffed
/// `FF 00` bytes and restart markers are part of it). The pieces concatenate to the
/// file up to its EOI. Returns whether the EOI was reached: a file cut short ends inside
/// a segment or a scan.
fn walk_jpeg(b: &[u8], mut piece: impl FnMut(Option<u8>, &[u8])) -> bool {
    if b.get(..2) != Some(&[0xFF, 0xD8][..]) {
        return false;
    }
    piece(Some(0xD8), &b[..2]);
    let mut i = 2;
    while i + 1 < b.len() {
        if b[i] != 0xFF {
            return false;
        }
        let marker = b[i + 1];
        match marker {
            0xFF => i += 1,
            0xD9 => {
                piece(Some(marker), &b[i..i + 2]);
                return true;
            }
            0x01 | 0xD0..=0xD7 => {
                piece(Some(marker), &b[i..i + 2]);
                i += 2;
            }
            _ => {
                let Some(len) = b.get(i + 2..i + 4) else {
                    return false;
                };
                let end = i + 2 + usize::from(u16::from_be_bytes([len[0], len[1]]));
                let Some(segment) = b.get(i..end) else {
                    return false;
                };
                piece(Some(marker), segment);
                i = end;
                if marker == 0xDA {
                    let start = i;
                    while i + 1 < b.len()
                        && !(b[i] == 0xFF && b[i + 1] != 0 && !(0xD0..=0xD7).contains(&b[i + 1]))
                    {
                        i += 1;
                    }
                    piece(None, &b[start..i]);
                }
            }
        }
    }
    false
}

fn sniff_format(bytes: &[u8]) -> Result<PhotoFormat, PhotoError> {
    // HEIF (HEIC is the iPhone default) is not among the image crate's signatures: an ISO
    // media file whose `ftyp` box names a HEIF brand.
    if bytes.len() >= 12 && &bytes[4..8] == b"ftyp" {
        let detected = match &bytes[8..12] {
            b"heic" | b"heix" | b"hevc" | b"heim" | b"heis" => Some("HEIC"),
            b"mif1" | b"msf1" => Some("HEIF"),
            _ => None,
        };
        if let Some(name) = detected {
            return Err(PhotoError::UnsupportedFormat {
                detected: Some(name.into()),
            });
        }
    }
    match image::guess_format(bytes) {
        Ok(ImageFormat::Jpeg) => Ok(PhotoFormat::Jpeg),
        Ok(ImageFormat::Png) => Ok(PhotoFormat::Png),
        Ok(other) => Err(PhotoError::UnsupportedFormat {
            detected: Some(format_name(other)),
        }),
        Err(_) => Err(PhotoError::UnsupportedFormat { detected: None }),
    }
}

fn format_name(format: ImageFormat) -> String {
    match format {
        ImageFormat::Gif => "GIF".into(),
        ImageFormat::WebP => "WebP".into(),
        ImageFormat::Tiff => "TIFF".into(),
        ImageFormat::Bmp => "BMP".into(),
        ImageFormat::Avif => "AVIF".into(),
        ImageFormat::Ico => "ICO".into(),
        ImageFormat::OpenExr => "OpenEXR".into(),
        ImageFormat::Hdr => "Radiance HDR".into(),
        ImageFormat::Qoi => "QOI".into(),
        other => format!("{other:?}"),
    }
}

fn check_dimensions(width: u32, height: u32, limits: &PhotoLimits) -> Result<(), PhotoError> {
    if width == 0 || height == 0 {
        return Err(PhotoError::NoPixels { width, height });
    }
    if u64::from(width) * u64::from(height) > limits.max_pixels {
        return Err(PhotoError::TooManyPixels {
            width,
            height,
            max: limits.max_pixels,
        });
    }
    if width > limits.max_side || height > limits.max_side {
        return Err(PhotoError::SideTooLong {
            width,
            height,
            max: limits.max_side,
        });
    }
    Ok(())
}

/// The number of colour components in a JPEG's frame header (1 grey, 3 YCbCr or RGB,
/// 4 CMYK or YCCK), `None` when no frame header precedes the first scan.
fn jpeg_component_count(bytes: &[u8]) -> Option<u8> {
    let mut at = 2; // after SOI
    loop {
        // Markers may be preceded by any number of 0xFF fill bytes.
        if *bytes.get(at)? != 0xFF {
            return None;
        }
        while *bytes.get(at)? == 0xFF {
            at += 1;
        }
        let marker = *bytes.get(at)?;
        at += 1;
        match marker {
            // Markers without a length: TEM, RSTn, SOI.
            0x01 | 0xD0..=0xD8 => continue,
            // SOF0–SOF15 except DHT (C4), JPG (C8) and DAC (CC): length, precision,
            // height, width, then the component count.
            0xC0..=0xCF if !matches!(marker, 0xC4 | 0xC8 | 0xCC) => {
                return bytes.get(at + 7).copied();
            }
            // Start of scan or end of image before any frame header.
            0xDA | 0xD9 => return None,
            _ => {
                let length = u16::from_be_bytes([*bytes.get(at)?, *bytes.get(at + 1)?]);
                at += usize::from(length);
            }
        }
    }
}

/// Whether an ICC profile calls itself sRGB in its description (ASCII in version 2
/// profiles, UTF-16BE in version 4 ones).
fn names_srgb(profile: &[u8]) -> bool {
    const UTF16: &[u8] = b"\0s\0R\0G\0B";
    profile.windows(4).any(|w| w == b"sRGB") || profile.windows(UTF16.len()).any(|w| w == UTF16)
}

/// Linear RGB from any decoded sample format: tables for 8 and 16 bits (16-bit samples go
/// straight to f32, keeping their precision), grey copied to the three channels, alpha
/// dropped.
/// The decoded pixels as RGB codes: 8-bit samples stay 8-bit and deeper ones (16-bit
/// PNGs) 16-bit; greyscale is copied to the three channels and alpha is dropped.
fn to_codes(image: DynamicImage) -> SrgbImage {
    let (w, h) = (image.width(), image.height());
    let channel_bits = image.color().bits_per_pixel() / u16::from(image.color().channel_count());
    match image {
        DynamicImage::ImageRgb8(b) => SrgbImage::from_srgb8(w, h, b.into_raw()),
        DynamicImage::ImageRgb16(b) => SrgbImage::from_srgb16(w, h, b.into_raw()),
        other if channel_bits > 8 => SrgbImage::from_srgb16(w, h, other.to_rgb16().into_raw()),
        other => SrgbImage::from_srgb8(w, h, other.to_rgb8().into_raw()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exif::{Field, Rational};

    /// An 8-bit image of every code somewhere (16 × 16 pixels).
    fn all_codes() -> SrgbImage {
        let codes = (0..16 * 16 * 3).map(|i| ((i * 97) % 256) as u8).collect();
        SrgbImage::from_srgb8(16, 16, codes)
    }

    #[test]
    fn blending_into_codes_is_blending_in_linear_light() {
        let draws = [
            (3u32, 4u32, [1.0f32, 1.0, 1.0], 0.25f32),
            (3, 4, [0.1, 0.9, 0.1], 1.0),
            (15, 0, [0.95, 0.1, 0.1], 0.5),
            (7, 9, [0.0, 0.0, 0.0], 0.25),
        ];
        let mut image = all_codes();
        let mut linear = image.to_linear();
        for &(x, y, colour, alpha) in &draws {
            image.blend(x, y, colour, alpha);
            // The reference: the same mix on the linear image, rounded to codes after
            // each draw as the image is.
            let p = &mut linear.pixels[(y * 16 + x) as usize];
            for c in 0..3 {
                p[c] += (colour[c] - p[c]) * alpha;
            }
            linear = LinearRgb::from_srgb8(16, 16, &linear.to_srgb8());
        }
        assert_eq!(image.to_srgb8(), linear.to_srgb8());
        // Nothing else moved.
        let (before, after) = (all_codes().to_srgb8(), image.to_srgb8());
        let touched: Vec<usize> = draws.iter().map(|d| (d.1 * 16 + d.0) as usize).collect();
        for (i, (a, b)) in before.chunks(3).zip(after.chunks(3)).enumerate() {
            if !touched.contains(&i) {
                assert_eq!(a, b, "pixel {i}");
            }
        }
        // 16-bit codes: the mix to 16-bit precision.
        let mut deep = SrgbImage::from_linear(&all_codes().to_linear(), BitDepth::Sixteen);
        let p = deep.get(5, 5);
        deep.blend(5, 5, [1.0, 0.0, 0.5], 0.25);
        let q = deep.get(5, 5);
        for (c, target) in [1.0f32, 0.0, 0.5].into_iter().enumerate() {
            assert!((q[c] - (p[c] + (target - p[c]) * 0.25)).abs() < 1e-4, "{c}");
        }
    }

    #[test]
    fn jpegs_of_codes_are_those_of_their_linear_image() {
        let image = all_codes();
        assert_eq!(
            encode_jpeg_srgb(&image, 85),
            encode_jpeg(&image.to_linear(), 85)
        );
        let deep = SrgbImage::from_linear(&image.to_linear(), BitDepth::Sixteen);
        assert_eq!(
            encode_jpeg_srgb(&deep, 85),
            encode_jpeg(&deep.to_linear(), 85)
        );
    }

    /// A JPEG (SOI, APP1 Exif, EOI) carrying `fields`, little- or big-endian.
    fn jpeg_with(fields: &[Field], little_endian: bool) -> Vec<u8> {
        let mut writer = exif::experimental::Writer::new();
        for f in fields {
            writer.push_field(f);
        }
        let mut tiff = std::io::Cursor::new(Vec::new());
        writer.write(&mut tiff, little_endian).unwrap();
        let tiff = tiff.into_inner();
        let mut out = vec![0xFF, 0xD8, 0xFF, 0xE1];
        out.extend_from_slice(&u16::try_from(tiff.len() + 8).unwrap().to_be_bytes());
        out.extend_from_slice(b"Exif\0\0");
        out.extend_from_slice(&tiff);
        out.extend_from_slice(&[0xFF, 0xD9]);
        out
    }

    fn field(tag: Tag, value: Value) -> Field {
        Field {
            tag,
            ifd_num: In::PRIMARY,
            value,
        }
    }

    #[test]
    fn focal_from_focal_plane_resolution_and_from_35mm() {
        // A 6000×4000 sensor 36 mm wide (6000 px / 36 mm), 50 mm lens: f = 8333.3 px.
        let fields = [
            field(Tag::Make, Value::Ascii(vec![b"Acme".to_vec()])),
            field(Tag::Model, Value::Ascii(vec![b"One".to_vec()])),
            field(Tag::Orientation, Value::Short(vec![1])),
            field(
                Tag::FocalLength,
                Value::Rational(vec![Rational::from((50, 1))]),
            ),
            field(Tag::FocalLengthIn35mmFilm, Value::Short(vec![50])),
            field(
                Tag::FocalPlaneXResolution,
                Value::Rational(vec![Rational::from((6000, 36))]),
            ),
            field(
                Tag::FocalPlaneYResolution,
                Value::Rational(vec![Rational::from((4000, 24))]),
            ),
            field(Tag::FocalPlaneResolutionUnit, Value::Short(vec![4])),
            field(Tag::PixelXDimension, Value::Long(vec![6000])),
            field(Tag::PixelYDimension, Value::Long(vec![4000])),
        ];
        for le in [false, true] {
            let meta = PhotoMetadata::read(&jpeg_with(&fields, le));
            assert_eq!(meta.make.as_deref(), Some("Acme"));
            assert_eq!(meta.orientation, Some(1));
            let f = meta.focal_px(6000, 4000).unwrap();
            assert!((f - 50.0 * 6000.0 / 36.0).abs() < 1e-6, "{f}");
            // Resized to half: half the focal length in pixels.
            let half = meta.focal_px(3000, 2000).unwrap();
            assert!((half - f / 2.0).abs() < 1e-6);
            // Without the sensor resolution: the 35 mm equivalent (full frame: the same).
            let only35 = PhotoMetadata {
                focal_plane_px_per_mm: None,
                ..meta.clone()
            };
            assert!((only35.focal_px(6000, 4000).unwrap() - f).abs() < 1.0);
            assert!(meta.same_camera(&meta.clone()));
        }
    }

    #[test]
    fn a_rotated_photo_measures_along_its_stored_width() {
        let fields = [
            field(Tag::Orientation, Value::Short(vec![6])),
            field(Tag::FocalLengthIn35mmFilm, Value::Short(vec![26])),
        ];
        let meta = PhotoMetadata::read(&jpeg_with(&fields, true));
        assert_eq!(meta.orientation, Some(6));
        // The diagonal is the same either way; the 35 mm value does not depend on it.
        let f = meta.focal_px(3000, 4000).unwrap();
        assert!((f - crate::camera::focal_from_35mm(26.0, 4000, 3000)).abs() < 1e-9);
    }

    #[test]
    fn the_bucketed_srgb8_encoder_gives_the_searched_code() {
        let e = Srgb8Encoder::get();
        // No bucket holds two thresholds.
        for (b, &k) in e.start.iter().enumerate() {
            let hi = f32::from_bits(((b as u32 + 1) << BUCKET_SHIFT) - 1);
            assert!(
                usize::from(e.search(hi)) <= usize::from(k) + 1,
                "bucket {b}"
            );
        }
        // Each threshold and its neighbours, the special values, and a stride over every
        // float in [0, 1].
        let mut values: Vec<f32> = e
            .thresholds
            .iter()
            .flat_map(|t| {
                (-2i32..=2).map(move |d| f32::from_bits(t.to_bits().wrapping_add_signed(d)))
            })
            .collect();
        values.extend([
            0.0,
            -0.0,
            1.0,
            1.0 - f32::EPSILON / 2.0,
            1.5,
            -1.0,
            f32::MIN_POSITIVE,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            -f32::NAN,
            f32::MAX,
        ]);
        values.extend((0..1.0f32.to_bits()).step_by(4099).map(f32::from_bits));
        for c in values {
            assert_eq!(e.encode(c), e.search(c), "{c:e} ({:#x})", c.to_bits());
        }
    }

    #[test]
    fn no_or_broken_exif_is_empty_metadata() {
        assert_eq!(PhotoMetadata::read(b""), PhotoMetadata::default());
        assert_eq!(
            PhotoMetadata::read(&[0xFF, 0xD8, 0xFF, 0xD9]),
            PhotoMetadata::default()
        );
        let mut broken = jpeg_with(
            &[field(
                Tag::FocalLength,
                Value::Rational(vec![Rational::from((50, 1))]),
            )],
            false,
        );
        let n = broken.len();
        broken.truncate(n - 10);
        let meta = PhotoMetadata::read(&broken);
        assert_eq!(meta.focal_px(100, 100), None);
        // Zero or absurd values are not focal lengths.
        let zero = PhotoMetadata::read(&jpeg_with(
            &[field(Tag::FocalLengthIn35mmFilm, Value::Short(vec![0]))],
            false,
        ));
        assert_eq!(zero.focal_px(100, 100), None);
    }
}
