//! Photo decoding and sanitising, on real files encoded here with the `image` crate's
//! encoders (plus a hand-written CMYK JPEG, which those encoders cannot produce).

use std::io::Cursor;
use std::sync::OnceLock;
use std::time::Instant;

use exif::{Field, In, Rational, Tag, Value};
use facefit_core::photo::{
    BitDepth, LinearRgb, ManyError, Photo, PhotoError, PhotoFormat, PhotoLimits, PhotoWarning,
    SrgbImage, decode, decode_many, dimensions, encode_png, linear_to_srgb, srgb_to_linear,
    strip_metadata,
};
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::PngEncoder;
use image::{
    DynamicImage, GrayAlphaImage, GrayImage, ImageBuffer, ImageEncoder, Luma, LumaA, Rgb, RgbImage,
    Rgba, RgbaImage,
};
use proptest::prelude::*;

// ---------------------------------------------------------------------------------------
// Building test files
// ---------------------------------------------------------------------------------------

fn png_of(image: &DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    image.write_with_encoder(PngEncoder::new(&mut out)).unwrap();
    out
}

fn jpeg_of(image: &DynamicImage, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    image
        .write_with_encoder(JpegEncoder::new_with_quality(&mut out, quality))
        .unwrap();
    out
}

/// The TIFF body of an EXIF block holding `fields`.
fn exif_tiff(fields: &[Field]) -> Vec<u8> {
    let mut writer = exif::experimental::Writer::new();
    for f in fields {
        writer.push_field(f);
    }
    let mut tiff = Cursor::new(Vec::new());
    writer.write(&mut tiff, false).unwrap();
    tiff.into_inner()
}

fn field(tag: Tag, value: Value) -> Field {
    Field {
        tag,
        ifd_num: In::PRIMARY,
        value,
    }
}

fn orientation_field(orientation: u16) -> Field {
    field(Tag::Orientation, Value::Short(vec![orientation]))
}

/// What a phone might record: orientation, camera, and where the photo was taken.
fn identifying_fields(orientation: u16) -> Vec<Field> {
    vec![
        orientation_field(orientation),
        field(Tag::Make, Value::Ascii(vec![b"Acme".to_vec()])),
        field(Tag::Model, Value::Ascii(vec![b"Phone 9".to_vec()])),
        field(Tag::GPSLatitudeRef, Value::Ascii(vec![b"N".to_vec()])),
        field(
            Tag::GPSLatitude,
            Value::Rational(vec![
                Rational::from((52, 1)),
                Rational::from((31, 1)),
                Rational::from((12, 1)),
            ]),
        ),
    ]
}

/// `jpeg` with an APP1 Exif segment carrying `fields` right after its SOI marker.
fn with_exif(jpeg: &[u8], fields: &[Field]) -> Vec<u8> {
    assert_eq!(&jpeg[..2], &[0xFF, 0xD8]);
    let tiff = exif_tiff(fields);
    let mut out = jpeg[..2].to_vec();
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&u16::try_from(tiff.len() + 8).unwrap().to_be_bytes());
    out.extend_from_slice(b"Exif\0\0");
    out.extend_from_slice(&tiff);
    out.extend_from_slice(&jpeg[2..]);
    out
}

/// A PNG of `image` with an eXIf chunk (`fields`) and optionally an ICC profile.
fn png_with_metadata(image: &DynamicImage, fields: &[Field], icc: Option<&[u8]>) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = PngEncoder::new(&mut out);
    if !fields.is_empty() {
        encoder.set_exif_metadata(exif_tiff(fields)).unwrap();
    }
    if let Some(icc) = icc {
        encoder.set_icc_profile(icc.to_vec()).unwrap();
    }
    image.write_with_encoder(encoder).unwrap();
    out
}

/// An image whose every pixel differs from its neighbours (so a wrong mapping shows).
fn varied_rgb(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        Rgb([
            (x * 37 + y * 11) as u8,
            (x * 5 + y * 71 + 3) as u8,
            (x * y * 13 + 200) as u8,
        ])
    })
}

/// A smooth image (JPEG keeps it well): gradients in each channel.
fn smooth_rgb(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        Rgb([
            (40 + x * 160 / width) as u8,
            (60 + y * 150 / height) as u8,
            (200 - (x + y) * 100 / (width + height)) as u8,
        ])
    })
}

/// Four flat quadrants: red top left, green top right, blue bottom left, white bottom right.
const CORNERS: [[u8; 3]; 4] = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]];

fn quadrants(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let i = usize::from(x >= width / 2) + 2 * usize::from(y >= height / 2);
        Rgb(CORNERS[i])
    })
}

/// The stored pixel shown at display position (x, y) for an EXIF orientation, written from
/// the EXIF definition of where the stored 0th row and 0th column go (`w`, `h`: the stored
/// size).
fn stored_position(orientation: u16, x: u32, y: u32, w: u32, h: u32) -> (u32, u32) {
    match orientation {
        1 => (x, y),
        2 => (w - 1 - x, y),
        3 => (w - 1 - x, h - 1 - y),
        4 => (x, h - 1 - y),
        // 0th row at the left, 0th column at the top: a transpose.
        5 => (y, x),
        // 0th row at the right, 0th column at the top: rotate 90° clockwise to display.
        6 => (y, h - 1 - x),
        // 0th row at the right, 0th column at the bottom.
        7 => (w - 1 - y, h - 1 - x),
        // 0th row at the left, 0th column at the bottom: rotate 90° counter-clockwise.
        8 => (w - 1 - y, x),
        _ => unreachable!(),
    }
}

/// The chunk types of a PNG file, in order.
fn png_chunks(png: &[u8]) -> Vec<String> {
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let mut at = 8;
    let mut chunks = Vec::new();
    while at + 8 <= png.len() {
        let length = u32::from_be_bytes(png[at..at + 4].try_into().unwrap()) as usize;
        chunks.push(String::from_utf8_lossy(&png[at + 4..at + 8]).into_owned());
        at += 12 + length;
    }
    chunks
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&u32::try_from(data.len()).unwrap().to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(&out[start..]);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// A well-formed PNG whose header claims `width × height` RGB8 pixels, with one tiny IDAT
/// chunk (an empty zlib stream): nothing close to that many pixels follows.
fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    png_chunk(&mut out, b"IHDR", &ihdr);
    png_chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9C, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// `jpeg` with its baseline frame header rewritten to claim `width × height`.
fn jpeg_claiming(jpeg: &[u8], width: u16, height: u16) -> Vec<u8> {
    let mut out = jpeg.to_vec();
    let sof = out
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .expect("a baseline JPEG");
    out[sof + 5..sof + 7].copy_from_slice(&height.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&width.to_be_bytes());
    out
}

/// Writes JPEG entropy-coded bits, stuffing a zero after every 0xFF byte.
struct BitWriter {
    out: Vec<u8>,
    acc: u32,
    n: u32,
}

impl BitWriter {
    fn put(&mut self, bits: u32, count: u32) {
        for i in (0..count).rev() {
            self.acc = (self.acc << 1) | ((bits >> i) & 1);
            self.n += 1;
            if self.n == 8 {
                let byte = self.acc as u8;
                self.out.push(byte);
                if byte == 0xFF {
                    self.out.push(0);
                }
                self.acc = 0;
                self.n = 0;
            }
        }
    }

    fn finish(mut self) -> Vec<u8> {
        while self.n != 0 {
            self.put(1, 1);
        }
        self.out
    }
}

/// A baseline JPEG with four components and an Adobe APP14 segment saying "CMYK, no
/// transform", as print workflows write them. Every 8×8 block is flat, so only DC
/// coefficients are coded: `block(bx, by)` gives its four stored samples (Adobe
/// convention: 255 means no ink). The `image` crate cannot encode CMYK, hence this.
fn cmyk_jpeg(blocks_x: u16, blocks_y: u16, block: impl Fn(u16, u16) -> [u8; 4]) -> Vec<u8> {
    let mut out = vec![0xFF, 0xD8];
    // APP14 "Adobe": version 100, flags 0 and 0, transform 0 (CMYK stored as is).
    out.extend_from_slice(&[0xFF, 0xEE, 0, 14]);
    out.extend_from_slice(b"Adobe");
    out.extend_from_slice(&[0, 100, 0, 0, 0, 0, 0]);
    // One quantisation table of ones.
    out.extend_from_slice(&[0xFF, 0xDB, 0, 67, 0]);
    out.extend_from_slice(&[1; 64]);
    // Frame: 8-bit, four components without subsampling, all on table 0.
    out.extend_from_slice(&[0xFF, 0xC0, 0, 20, 8]);
    out.extend_from_slice(&(blocks_y * 8).to_be_bytes());
    out.extend_from_slice(&(blocks_x * 8).to_be_bytes());
    out.push(4);
    for id in 1..=4 {
        out.extend_from_slice(&[id, 0x11, 0]);
    }
    // DC table: categories 0–11, all 4-bit codes (the category itself).
    out.extend_from_slice(&[0xFF, 0xC4, 0, 31, 0x00]);
    let mut counts = [0u8; 16];
    counts[3] = 12;
    out.extend_from_slice(&counts);
    out.extend(0..12u8);
    // AC table: only end-of-block, code 00.
    out.extend_from_slice(&[0xFF, 0xC4, 0, 20, 0x10]);
    let mut counts = [0u8; 16];
    counts[1] = 1;
    out.extend_from_slice(&counts);
    out.push(0x00);
    // One interleaved scan of all four components.
    out.extend_from_slice(&[0xFF, 0xDA, 0, 14, 4]);
    for id in 1..=4 {
        out.extend_from_slice(&[id, 0x00]);
    }
    out.extend_from_slice(&[0, 63, 0]);
    let mut bits = BitWriter {
        out: Vec::new(),
        acc: 0,
        n: 0,
    };
    let mut previous = [0i32; 4];
    for by in 0..blocks_y {
        for bx in 0..blocks_x {
            let samples = block(bx, by);
            for (c, &sample) in samples.iter().enumerate() {
                // A flat block's DC coefficient is 8 × its level-shifted sample.
                let dc = 8 * (i32::from(sample) - 128);
                let diff = dc - previous[c];
                previous[c] = dc;
                let category = 32 - diff.unsigned_abs().leading_zeros();
                bits.put(category, 4);
                if category > 0 {
                    let value = if diff > 0 {
                        diff
                    } else {
                        diff + (1 << category) - 1
                    };
                    bits.put(value as u32, category);
                }
                bits.put(0b00, 2);
            }
        }
    }
    out.extend(bits.finish());
    out.extend_from_slice(&[0xFF, 0xD9]);
    out
}

// ---------------------------------------------------------------------------------------
// Checking
// ---------------------------------------------------------------------------------------

fn decoded(bytes: &[u8]) -> Photo {
    decode(bytes, &PhotoLimits::default()).unwrap()
}

/// Largest difference between two 8-bit buffers of one size.
fn max_diff(a: &[u8], b: &[u8]) -> u8 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap()
}

fn mean_diff(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    let total: u64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    total as f64 / a.len() as f64
}

fn srgb8_at(image: &SrgbImage, x: u32, y: u32) -> [u8; 3] {
    let one = LinearRgb {
        width: 1,
        height: 1,
        pixels: vec![image.get(x, y)],
    };
    one.to_srgb8().try_into().unwrap()
}

fn close(a: [u8; 3], b: [u8; 3], tolerance: u8) -> bool {
    a.iter().zip(&b).all(|(x, y)| x.abs_diff(*y) <= tolerance)
}

// ---------------------------------------------------------------------------------------
// The sRGB curves
// ---------------------------------------------------------------------------------------

#[test]
fn srgb_curves_are_the_iec_61966_2_1_pieces() {
    // The linear segment up to the breakpoint, the power segment above it.
    assert_eq!(srgb_to_linear(0.0), 0.0);
    assert_eq!(srgb_to_linear(1.0), 1.0);
    assert!((srgb_to_linear(0.04) - 0.04 / 12.92).abs() < 1e-9);
    assert!((srgb_to_linear(0.04045) - 0.04045 / 12.92).abs() < 1e-9);
    let half = ((0.5f64 + 0.055) / 1.055).powf(2.4) as f32;
    assert!((srgb_to_linear(0.5) - half).abs() < 1e-7);
    assert!((srgb_to_linear(0.5) - 0.214_041).abs() < 1e-6);
    assert_eq!(linear_to_srgb(0.0), 0.0);
    assert!((linear_to_srgb(1.0) - 1.0).abs() < 1e-7);
    assert!((linear_to_srgb(0.003) - 0.003 * 12.92).abs() < 1e-9);
    assert!((linear_to_srgb(0.214_041) - 0.5).abs() < 1e-6);
    // The pieces meet at the breakpoints (continuity) and the curves are inverses.
    let below = srgb_to_linear(0.04045);
    let above = srgb_to_linear(0.040_450_01);
    assert!((above - below).abs() < 1e-6);
    let mut previous = -1.0;
    for i in 0..=1000 {
        let c = i as f32 / 1000.0;
        let linear = srgb_to_linear(c);
        assert!(linear > previous, "monotonic at {c}");
        previous = linear;
        assert!((linear_to_srgb(linear) - c).abs() < 1e-6, "inverse at {c}");
    }
}

#[test]
fn every_srgb8_code_round_trips_through_linear_light() {
    let codes: Vec<u8> = (0..=255u8).flat_map(|v| [v, 255 - v, v / 2]).collect();
    let linear = LinearRgb::from_srgb8(256, 1, &codes);
    assert_eq!(linear.pixels.len(), 256);
    assert_eq!(linear.get(255, 0)[0], 1.0);
    assert!((linear.get(128, 0)[0] - srgb_to_linear(128.0 / 255.0)).abs() < 1e-7);
    assert_eq!(linear.to_srgb8(), codes);
    // Out-of-range linear values clamp; NaN becomes black.
    let odd = LinearRgb {
        width: 2,
        height: 1,
        pixels: vec![[-0.5, 2.0, f32::NAN], [f32::INFINITY, 1e-9, 0.5]],
    };
    assert_eq!(odd.to_srgb8(), vec![0, 255, 0, 255, 0, 188]);
    // An image of several of the encoder's parallel runs (and a part of one), each code
    // in its own place: every pixel comes back where it was.
    let (w, h) = (389u32, 401u32);
    let codes: Vec<u8> = (0..w * h * 3)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
        .collect();
    assert_eq!(LinearRgb::from_srgb8(w, h, &codes).to_srgb8(), codes);
}

#[test]
#[should_panic(expected = "RGB8 image has 12 bytes")]
fn from_srgb8_refuses_a_buffer_of_the_wrong_size() {
    LinearRgb::from_srgb8(2, 2, &[0; 11]);
}

#[test]
#[should_panic(expected = "RGB image has 12 codes, not 11")]
fn an_srgb_image_refuses_a_buffer_of_the_wrong_size() {
    SrgbImage::from_srgb16(2, 2, vec![0; 11]);
}

#[test]
#[should_panic(expected = "an empty image has no pixels to sample")]
fn an_empty_srgb_image_cannot_be_sampled() {
    SrgbImage::from_srgb8(0, 3, Vec::new()).bilinear([0.5, 0.5]);
}

#[test]
fn an_srgb_image_reads_its_codes_through_the_exact_curve() {
    // 8-bit: every code, the same linear light as LinearRgb::from_srgb8, codes unchanged.
    let codes: Vec<u8> = (0..=255u8).flat_map(|v| [v, 255 - v, v / 2]).collect();
    let eight = SrgbImage::from_srgb8(128, 2, codes.clone());
    let linear = LinearRgb::from_srgb8(128, 2, &codes);
    assert_eq!(eight.to_linear(), linear);
    assert_eq!(eight.get(5, 1), linear.get(5, 1));
    assert_eq!(eight.to_srgb8(), codes);
    assert_eq!(SrgbImage::from_linear(&linear, BitDepth::Eight), eight);

    // 16-bit: every code decodes to the exact curve and encodes back to itself.
    let codes: Vec<u16> = (0..=u16::MAX)
        .flat_map(|v| [v, u16::MAX - v, v / 3])
        .collect();
    let sixteen = SrgbImage::from_srgb16(256, 256, codes);
    assert_eq!(sixteen.depth(), BitDepth::Sixteen);
    let linear = sixteen.to_linear();
    for (i, p) in linear.pixels.iter().enumerate() {
        let v = i as u16;
        let exact = srgb_to_linear(f32::from(v) / 65535.0);
        assert!((p[0] - exact).abs() <= 1e-6 * exact, "code {v}");
    }
    assert_eq!(SrgbImage::from_linear(&linear, BitDepth::Sixteen), sixteen);
    // To 8 bits through linear light, as LinearRgb encodes it.
    assert_eq!(sixteen.to_srgb8(), linear.to_srgb8());
}

#[test]
fn srgb_image_bilinear_interpolates_linear_light_between_pixel_centres() {
    let codes = vec![0, 60, 255, 255, 30, 0, 128, 128, 128, 10, 200, 90];
    let image = SrgbImage::from_srgb8(2, 2, codes);
    let px = |x, y| image.get(x, y);
    // At the centres: the pixels themselves.
    for (x, y) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
        assert_eq!(image.bilinear([x as f32 + 0.5, y as f32 + 0.5]), px(x, y));
    }
    // Between centres: the mean of the linear values (not of the codes).
    let mid = image.bilinear([1.0, 1.0]);
    for k in 0..3 {
        let mean = (px(0, 0)[k] + px(1, 0)[k] + px(0, 1)[k] + px(1, 1)[k]) / 4.0;
        assert!((mid[k] - mean).abs() < 1e-6, "{mid:?}");
    }
    let left = image.bilinear([0.5, 0.75]);
    assert!((left[0] - (0.75 * px(0, 0)[0] + 0.25 * px(0, 1)[0])).abs() < 1e-6);
    // Beyond the edge: clamped to the edge pixels.
    assert_eq!(image.bilinear([-3.0, -3.0]), px(0, 0));
    assert_eq!(image.bilinear([9.0, 0.2]), px(1, 0));
    assert_eq!(image.bilinear([9.0, 9.0]), px(1, 1));
    // One row, one column, one pixel: no neighbour past the edge is read.
    let row = SrgbImage::from_srgb8(3, 1, vec![0, 0, 0, 255, 255, 255, 9, 9, 9]);
    let half = row.bilinear([1.0, 7.0]);
    assert!((half[1] - 0.5 * row.get(1, 0)[1]).abs() < 1e-6, "{half:?}");
    assert_eq!(row.bilinear([2.9, 0.5]), row.get(2, 0));
    let column = SrgbImage::from_srgb16(1, 2, vec![0, 0, 0, 65535, 65535, 65535]);
    assert_eq!(column.bilinear([0.7, 1.0]), [0.5; 3]);
    let one = SrgbImage::from_srgb8(1, 1, vec![200, 10, 90]);
    assert_eq!(one.bilinear([5.0, -5.0]), one.get(0, 0));
    // A NaN coordinate reads as the first column or row, never past the image.
    assert_eq!(image.bilinear([f32::NAN, 1.5]), px(0, 1));
    assert_eq!(image.bilinear([f32::NAN, f32::NAN]), px(0, 0));
}

// ---------------------------------------------------------------------------------------
// Formats and sample types
// ---------------------------------------------------------------------------------------

#[test]
fn an_8_bit_png_round_trips_exactly() {
    let original = varied_rgb(37, 23);
    let photo = decoded(&png_of(&original.clone().into()));
    assert_eq!(photo.format, PhotoFormat::Png);
    assert_eq!((photo.image.width(), photo.image.height()), (37, 23));
    assert_eq!(photo.warnings, vec![]);
    assert_eq!(photo.metadata.orientation, None);
    assert_eq!(photo.image.to_srgb8(), original.as_raw().clone());
    let (x, y) = (5, 7);
    let p = original.get_pixel(x, y).0;
    assert_eq!(
        photo.image.get(x, y)[1],
        srgb_to_linear(f32::from(p[1]) / 255.0)
    );
}

#[test]
fn an_rgb_jpeg_decodes_within_tolerance() {
    let original = smooth_rgb(160, 120);
    let photo = decoded(&jpeg_of(&original.clone().into(), 95));
    assert_eq!(photo.format, PhotoFormat::Jpeg);
    assert_eq!(photo.warnings, vec![]);
    assert_eq!((photo.image.width(), photo.image.height()), (160, 120));
    let back = photo.image.to_srgb8();
    let (mean, max) = (
        mean_diff(&back, original.as_raw()),
        max_diff(&back, original.as_raw()),
    );
    assert!(mean < 1.0 && max <= 6, "mean {mean}, max {max}");
}

#[test]
fn a_16_bit_png_keeps_its_precision() {
    // A horizontal ramp over the whole 16-bit range: 4096 columns, steps of 16 codes,
    // far finer than 8 bits can tell apart.
    let ramp: ImageBuffer<Rgb<u16>, Vec<u16>> = ImageBuffer::from_fn(4096, 2, |x, y| {
        let v = (x * 16) as u16;
        Rgb([v, v / 2 + y as u16, 65535 - v])
    });
    let photo = decoded(&png_of(&DynamicImage::ImageRgb16(ramp.clone())));
    assert_eq!(photo.warnings, vec![PhotoWarning::SixteenBit]);
    for x in [0, 1, 7, 100, 2048, 4095] {
        let stored = ramp.get_pixel(x, 1).0;
        let got = photo.image.get(x, 1);
        for c in 0..3 {
            let expected = srgb_to_linear(f32::from(stored[c]) / 65535.0);
            assert!((got[c] - expected).abs() < 1e-6, "x {x} c {c}");
        }
    }
    // Sixteen neighbouring columns share one 8-bit code but not one 16-bit value.
    let eight_bit = decoded(&png_of(
        &DynamicImage::ImageRgb16(ramp.clone()).to_rgb8().into(),
    ));
    assert_eq!(photo.image.depth(), BitDepth::Sixteen);
    assert_eq!(eight_bit.image.depth(), BitDepth::Eight);
    let distinct = |image: &SrgbImage| {
        let mut values: Vec<u32> = (0..4096).map(|x| image.get(x, 0)[0].to_bits()).collect();
        values.dedup();
        values.len()
    };
    assert_eq!(distinct(&photo.image), 4096);
    assert!(distinct(&eight_bit.image) <= 256);
    assert_ne!(photo.image, eight_bit.image);
    // Where they differ, the 16-bit decode is the closer one to the true value.
    let x = 1000;
    let truth = srgb_to_linear(f32::from(ramp.get_pixel(x, 0).0[0]) / 65535.0);
    let error16 = (photo.image.get(x, 0)[0] - truth).abs();
    let error8 = (eight_bit.image.get(x, 0)[0] - truth).abs();
    assert!(error16 < 1e-6 && error8 > 1e-4, "{error16} {error8}");
}

#[test]
fn greyscale_pngs_and_jpegs_become_grey_rgb() {
    let grey = GrayImage::from_fn(40, 24, |x, y| Luma([(x * 6 + y) as u8]));
    let photo = decoded(&png_of(&grey.clone().into()));
    assert_eq!(photo.warnings, vec![PhotoWarning::Greyscale]);
    let expected: Vec<u8> = grey.as_raw().iter().flat_map(|&v| [v, v, v]).collect();
    assert_eq!(photo.image.to_srgb8(), expected);

    let grey16: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_fn(40, 24, |x, y| Luma([(x * 1500 + y * 3) as u16]));
    let photo = decoded(&png_of(&DynamicImage::ImageLuma16(grey16.clone())));
    assert_eq!(
        photo.warnings,
        vec![PhotoWarning::SixteenBit, PhotoWarning::Greyscale]
    );
    let p = photo.image.get(13, 5);
    assert_eq!(p[0], p[1]);
    assert_eq!(p[1], p[2]);
    let expected = srgb_to_linear(f32::from(grey16.get_pixel(13, 5).0[0]) / 65535.0);
    assert!((p[0] - expected).abs() < 1e-6);

    let smooth = GrayImage::from_fn(64, 48, |x, y| Luma([(30 + x * 2 + y) as u8]));
    let photo = decoded(&jpeg_of(&smooth.clone().into(), 95));
    assert_eq!(photo.format, PhotoFormat::Jpeg);
    assert_eq!(photo.warnings, vec![PhotoWarning::Greyscale]);
    let back = photo.image.to_srgb8();
    assert!(back.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]));
    let grey_back: Vec<u8> = back.chunks_exact(3).map(|p| p[0]).collect();
    assert!(max_diff(&grey_back, smooth.as_raw()) <= 3);
}

#[test]
fn alpha_is_dropped_not_composited() {
    // Colour under fully transparent pixels too: the colour must survive untouched.
    let rgba = RgbaImage::from_fn(30, 20, |x, y| {
        let Rgb([r, g, b]) = *varied_rgb(30, 20).get_pixel(x, y);
        Rgba([r, g, b, (x * 9) as u8])
    });
    let photo = decoded(&png_of(&rgba.clone().into()));
    assert_eq!(photo.warnings, vec![PhotoWarning::HasAlpha]);
    assert_eq!(
        photo.image.to_srgb8(),
        DynamicImage::from(rgba).to_rgb8().into_raw()
    );

    let grey_alpha = GrayAlphaImage::from_fn(8, 8, |x, y| LumaA([(x * 30) as u8, (y * 30) as u8]));
    let photo = decoded(&png_of(&grey_alpha.into()));
    assert_eq!(
        photo.warnings,
        vec![PhotoWarning::Greyscale, PhotoWarning::HasAlpha]
    );
    assert_eq!(srgb8_at(&photo.image, 5, 0), [150, 150, 150]);

    let rgba16: ImageBuffer<Rgba<u16>, Vec<u16>> =
        ImageBuffer::from_fn(8, 8, |x, y| Rgba([x as u16 * 9000, 500, 60000, y as u16]));
    let photo = decoded(&png_of(&DynamicImage::ImageRgba16(rgba16)));
    assert_eq!(
        photo.warnings,
        vec![PhotoWarning::SixteenBit, PhotoWarning::HasAlpha]
    );
    assert!((photo.image.get(3, 0)[0] - srgb_to_linear(27000.0 / 65535.0)).abs() < 1e-6);
}

#[test]
fn a_cmyk_jpeg_arrives_as_rgb_with_a_warning() {
    // Stored Adobe-style (255 = no ink): paper white, pure cyan, pure magenta, 50 % black.
    let colours = [
        [255, 255, 255, 255],
        [0, 255, 255, 255],
        [255, 0, 255, 255],
        [255, 255, 255, 128],
    ];
    let jpeg = cmyk_jpeg(4, 2, |bx, by| colours[usize::from(bx + by) % 4]);
    let photo = decoded(&jpeg);
    assert_eq!(photo.format, PhotoFormat::Jpeg);
    assert_eq!(photo.warnings, vec![PhotoWarning::Cmyk]);
    assert_eq!((photo.image.width(), photo.image.height()), (32, 16));
    // The decoder multiplies each stored ink by the stored black: R = C·K / 255 and so on.
    let expected = [
        [255, 255, 255],
        [0, 255, 255],
        [255, 0, 255],
        [128, 128, 128],
    ];
    for by in 0..2u32 {
        for bx in 0..4u32 {
            let want = expected[(bx + by) as usize % 4];
            let got = srgb8_at(&photo.image, bx * 8 + 4, by * 8 + 4);
            assert!(close(got, want, 2), "block {bx},{by}: {got:?} vs {want:?}");
        }
    }
    // Sanitising writes an ordinary RGB JPEG of the same colours.
    let clean = strip_metadata(&jpeg, &PhotoLimits::default()).unwrap();
    let again = decoded(&clean);
    assert_eq!(again.warnings, vec![]);
    assert!(close(srgb8_at(&again.image, 12, 4), [0, 255, 255], 8));
}

#[test]
fn embedded_colour_profiles_other_than_srgb_are_flagged() {
    let image: DynamicImage = varied_rgb(8, 8).into();
    let p3 = b"fake profile: desc Display P3, primaries ...".as_slice();
    let photo = decoded(&png_with_metadata(&image, &[], Some(p3)));
    assert_eq!(photo.warnings, vec![PhotoWarning::NonSrgbProfile]);
    let srgb = b"fake profile: desc sRGB IEC61966-2.1".as_slice();
    assert_eq!(
        decoded(&png_with_metadata(&image, &[], Some(srgb))).warnings,
        vec![]
    );
    let srgb_v4 = b"mluc\0\0\0\0\0s\0R\0G\0B\0 \0v\x004".as_slice();
    assert_eq!(
        decoded(&png_with_metadata(&image, &[], Some(srgb_v4))).warnings,
        vec![]
    );
}

// ---------------------------------------------------------------------------------------
// EXIF orientation
// ---------------------------------------------------------------------------------------

#[test]
fn every_exif_orientation_puts_the_marked_corners_where_they_belong_in_a_jpeg() {
    // Quadrants of 48×32 pixels, aligned to the JPEG's 16×16 colour blocks.
    let (w, h) = (96, 64);
    let jpeg = jpeg_of(&quadrants(w, h).into(), 95);
    for orientation in 1..=8u16 {
        let photo = decoded(&with_exif(&jpeg, &[orientation_field(orientation)]));
        assert_eq!(photo.metadata.orientation, Some(orientation));
        let (dw, dh) = (photo.image.width(), photo.image.height());
        if orientation >= 5 {
            assert_eq!(
                (dw, dh),
                (h, w),
                "orientation {orientation} swaps the sides"
            );
        } else {
            assert_eq!((dw, dh), (w, h));
        }
        let rotated = photo
            .warnings
            .contains(&PhotoWarning::Rotated { orientation });
        assert_eq!(rotated, orientation != 1);
        // Each display corner shows the stored corner the EXIF definition sends there.
        for (x, y) in [(4, 4), (dw - 5, 4), (4, dh - 5), (dw - 5, dh - 5)] {
            let (sx, sy) = stored_position(orientation, x, y, w, h);
            let want = CORNERS[usize::from(sx >= w / 2) + 2 * usize::from(sy >= h / 2)];
            let got = srgb8_at(&photo.image, x, y);
            assert!(
                close(got, want, 12),
                "orientation {orientation} at ({x},{y}): {got:?}, expected {want:?}"
            );
        }
    }
}

#[test]
fn every_exif_orientation_maps_each_pixel_exactly_in_a_png() {
    let (w, h) = (5, 3);
    let stored = varied_rgb(w, h);
    for orientation in 1..=8u16 {
        let png = png_with_metadata(
            &stored.clone().into(),
            &[orientation_field(orientation)],
            None,
        );
        let photo = decoded(&png);
        assert_eq!(photo.metadata.orientation, Some(orientation));
        let (dw, dh) = (photo.image.width(), photo.image.height());
        assert_eq!((dw, dh), if orientation >= 5 { (h, w) } else { (w, h) });
        for y in 0..dh {
            for x in 0..dw {
                let (sx, sy) = stored_position(orientation, x, y, w, h);
                assert_eq!(
                    srgb8_at(&photo.image, x, y),
                    stored.get_pixel(sx, sy).0,
                    "orientation {orientation} at ({x},{y})"
                );
            }
        }
    }
}

#[test]
fn the_focal_length_in_pixels_follows_the_applied_orientation() {
    // A portrait shot stored landscape (orientation 6) with a 35 mm equivalent of 26 mm.
    let jpeg = jpeg_of(&smooth_rgb(64, 48).into(), 90);
    let fields = [
        orientation_field(6),
        field(Tag::FocalLengthIn35mmFilm, Value::Short(vec![26])),
    ];
    let photo = decoded(&with_exif(&jpeg, &fields));
    assert_eq!((photo.image.width(), photo.image.height()), (48, 64));
    let upright = photo
        .metadata
        .focal_px(photo.image.width(), photo.image.height())
        .unwrap();
    let stored = facefit_core::camera::focal_from_35mm(26.0, 64, 48);
    assert!((upright - stored).abs() < 1e-9);
}

// ---------------------------------------------------------------------------------------
// Limits
// ---------------------------------------------------------------------------------------

#[test]
fn a_header_claiming_100000_by_100000_pixels_is_refused_before_decoding() {
    let bomb = png_claiming(100_000, 100_000);
    assert!(bomb.len() < 100);
    let started = Instant::now();
    let error = decode(&bomb, &PhotoLimits::default()).unwrap_err();
    assert_eq!(
        error,
        PhotoError::TooManyPixels {
            width: 100_000,
            height: 100_000,
            max: 50_000_000
        }
    );
    assert!(
        started.elapsed().as_millis() < 500,
        "refused from the header alone"
    );
    assert_eq!(
        strip_metadata(&bomb, &PhotoLimits::default()).unwrap_err(),
        error
    );
    let message = error.to_string();
    assert!(message.contains("100000×100000"), "{message}");
    assert!(message.contains("50000000"), "{message}");

    // A long thin image within the pixel budget is refused by its side.
    assert_eq!(
        decode(&png_claiming(20_000, 10), &PhotoLimits::default()).unwrap_err(),
        PhotoError::SideTooLong {
            width: 20_000,
            height: 10,
            max: 12_000
        }
    );
    // No pixels at all: the decoder's own header check refuses it, or ours.
    let error = decode(&png_claiming(0, 10), &PhotoLimits::default()).unwrap_err();
    assert!(
        matches!(error, PhotoError::Corrupt(_) | PhotoError::NoPixels { .. }),
        "{error:?}"
    );
}

#[test]
fn a_jpeg_header_claiming_a_huge_frame_is_refused_before_decoding() {
    let jpeg = jpeg_of(&smooth_rgb(32, 32).into(), 80);
    let huge = jpeg_claiming(&jpeg, 60_000, 50_000);
    assert_eq!(
        decode(&huge, &PhotoLimits::default()).unwrap_err(),
        PhotoError::TooManyPixels {
            width: 60_000,
            height: 50_000,
            max: 50_000_000
        }
    );
}

#[test]
fn each_limit_is_enforced_on_a_real_photo() {
    let png = png_of(&varied_rgb(40, 30).into());
    let jpeg = jpeg_of(&smooth_rgb(40, 30).into(), 90);
    for file in [&png, &jpeg] {
        let small_file = PhotoLimits {
            max_bytes: 100,
            ..PhotoLimits::default()
        };
        let error = decode(file, &small_file).unwrap_err();
        assert_eq!(
            error,
            PhotoError::TooLarge {
                bytes: file.len(),
                max: 100
            }
        );
        assert!(
            error.to_string().contains("the limit of 100 bytes"),
            "{error}"
        );
        let few_pixels = PhotoLimits {
            max_pixels: 1000,
            ..PhotoLimits::default()
        };
        assert_eq!(
            decode(file, &few_pixels).unwrap_err(),
            PhotoError::TooManyPixels {
                width: 40,
                height: 30,
                max: 1000
            }
        );
        let short_sides = PhotoLimits {
            max_side: 32,
            ..PhotoLimits::default()
        };
        assert_eq!(
            decode(file, &short_sides).unwrap_err(),
            PhotoError::SideTooLong {
                width: 40,
                height: 30,
                max: 32
            }
        );
        // Exactly at every limit is fine.
        let exact = PhotoLimits {
            max_bytes: file.len(),
            max_pixels: 1200,
            max_side: 40,
        };
        assert!(decode(file, &exact).is_ok());
    }
    let defaults = PhotoLimits::default();
    assert_eq!(defaults.max_bytes, 40 * 1024 * 1024);
    assert_eq!(defaults.max_pixels, 50_000_000);
    assert_eq!(defaults.max_side, 12_000);
}

// ---------------------------------------------------------------------------------------
// Sanitised copies
// ---------------------------------------------------------------------------------------

#[test]
fn strip_metadata_leaves_no_exif_in_a_jpeg_and_keeps_its_pixels() {
    let jpeg = jpeg_of(&smooth_rgb(96, 64).into(), 95);
    let tagged = with_exif(&jpeg, &identifying_fields(6));
    let original = decoded(&tagged);
    assert_eq!(original.metadata.make.as_deref(), Some("Acme"));

    let clean = strip_metadata(&tagged, &PhotoLimits::default()).unwrap();
    for needle in [
        &b"Exif"[..],
        b"Acme",
        b"Phone 9",
        b"ICC_PROFILE",
        b"http://ns.adobe.com",
    ] {
        assert!(
            !clean.windows(needle.len()).any(|w| w == needle),
            "{:?} survived",
            String::from_utf8_lossy(needle)
        );
    }
    let copy = decoded(&clean);
    assert_eq!(copy.format, PhotoFormat::Jpeg);
    assert_eq!(copy.metadata, Default::default());
    // Already upright: no orientation left to apply.
    assert_eq!(copy.warnings, vec![]);
    assert_eq!(
        (copy.image.width(), copy.image.height()),
        (original.image.width(), original.image.height())
    );
    let (a, b) = (copy.image.to_srgb8(), original.image.to_srgb8());
    let (mean, max) = (mean_diff(&a, &b), max_diff(&a, &b));
    assert!(mean < 1.0 && max <= 8, "mean {mean}, max {max}");
}

#[test]
fn strip_metadata_leaves_only_image_chunks_in_a_png_and_keeps_its_pixels_exactly() {
    let stored = varied_rgb(12, 7);
    let icc = b"fake profile: desc Display P3".as_slice();
    let tagged = png_with_metadata(&stored.clone().into(), &identifying_fields(8), Some(icc));
    assert!(png_chunks(&tagged).iter().any(|c| c == "eXIf"));
    assert!(png_chunks(&tagged).iter().any(|c| c == "iCCP"));
    let original = decoded(&tagged);
    assert_eq!(original.metadata.orientation, Some(8));

    let clean = strip_metadata(&tagged, &PhotoLimits::default()).unwrap();
    let chunks = png_chunks(&clean);
    assert!(
        chunks
            .iter()
            .all(|c| c == "IHDR" || c == "IDAT" || c == "IEND"),
        "{chunks:?}"
    );
    assert!(!clean.windows(4).any(|w| w == b"Acme"));
    let copy = decoded(&clean);
    assert_eq!(copy.format, PhotoFormat::Png);
    assert_eq!(copy.metadata, Default::default());
    assert_eq!(copy.warnings, vec![]);
    assert_eq!(copy.image, original.image);
    assert_eq!((copy.image.width(), copy.image.height()), (7, 12));
}

#[test]
fn strip_metadata_keeps_16_bit_and_alpha_pngs_lossless() {
    let deep: ImageBuffer<Rgba<u16>, Vec<u16>> = ImageBuffer::from_fn(9, 6, |x, y| {
        Rgba([x as u16 * 7001, y as u16 * 99, 12345, 40000])
    });
    let tagged = png_with_metadata(
        &DynamicImage::ImageRgba16(deep),
        &identifying_fields(1),
        None,
    );
    let clean = strip_metadata(&tagged, &PhotoLimits::default()).unwrap();
    assert!(!png_chunks(&clean).iter().any(|c| c == "eXIf"));
    let (original, copy) = (decoded(&tagged), decoded(&clean));
    assert_eq!(copy.image, original.image);
    assert_eq!(
        copy.warnings,
        vec![PhotoWarning::SixteenBit, PhotoWarning::HasAlpha]
    );
}

#[test]
fn encode_png_writes_pixels_and_nothing_else() {
    let stored = varied_rgb(20, 10);
    let tagged = png_with_metadata(&stored.clone().into(), &identifying_fields(3), None);
    let photo = decoded(&tagged);
    let png = encode_png(&photo.image.to_linear());
    let chunks = png_chunks(&png);
    assert_eq!(chunks.first().map(String::as_str), Some("IHDR"));
    assert_eq!(chunks.last().map(String::as_str), Some("IEND"));
    assert!(
        chunks[1..chunks.len() - 1].iter().all(|c| c == "IDAT"),
        "{chunks:?}"
    );
    let again = decoded(&png);
    assert_eq!(again.warnings, vec![]);
    assert_eq!(again.image, photo.image);
    // Rotated by 180° when decoded, and stored that way.
    assert_eq!(srgb8_at(&again.image, 0, 0), stored.get_pixel(19, 9).0);
}

// ---------------------------------------------------------------------------------------
// Refusals and their messages
// ---------------------------------------------------------------------------------------

#[test]
fn damaged_files_are_corrupt_with_the_decoders_message() {
    let png = png_of(&varied_rgb(40, 30).into());
    let limits = PhotoLimits::default();
    // Cut in the middle of the pixel data.
    let Err(PhotoError::Corrupt(message)) = decode(&png[..png.len() / 2], &limits) else {
        panic!("a truncated PNG is corrupt");
    };
    assert!(!message.is_empty());
    // A flipped byte in the header fails its checksum.
    let mut bad_crc = png.clone();
    bad_crc[20] ^= 0x40;
    let error = decode(&bad_crc, &limits).unwrap_err();
    assert!(matches!(error, PhotoError::Corrupt(_)), "{error:?}");
    assert!(
        error
            .to_string()
            .starts_with("the photo is damaged or incomplete (")
    );
    // Only the signature.
    assert!(matches!(
        decode(&png[..8], &limits),
        Err(PhotoError::Corrupt(_))
    ));

    let jpeg = jpeg_of(&smooth_rgb(40, 30).into(), 90);
    // Cut inside the headers: no frame to decode.
    let error = decode(&jpeg[..40], &limits).unwrap_err();
    assert!(matches!(error, PhotoError::Corrupt(_)), "{error:?}");
    // A JPEG without its end is still decoded as far as it goes, or refused: never a panic.
    let _ = decode(&jpeg[..jpeg.len() / 2], &limits);
}

#[test]
fn files_that_are_not_jpeg_or_png_are_named() {
    let limits = PhotoLimits::default();
    assert_eq!(decode(b"", &limits).unwrap_err(), PhotoError::Empty);
    let heic = b"\0\0\0\x18ftypheic\0\0\0\0mif1heic";
    let error = decode(heic, &limits).unwrap_err();
    assert_eq!(
        error,
        PhotoError::UnsupportedFormat {
            detected: Some("HEIC".into())
        }
    );
    assert!(
        error.to_string().contains("(it looks like HEIC)"),
        "{error}"
    );
    let gif = b"GIF89a\x01\0\x01\0\0\0\0;";
    assert_eq!(
        decode(gif, &limits).unwrap_err(),
        PhotoError::UnsupportedFormat {
            detected: Some("GIF".into())
        }
    );
    let webp = b"RIFF\x10\0\0\0WEBPVP8 ";
    assert_eq!(
        decode(webp, &limits).unwrap_err(),
        PhotoError::UnsupportedFormat {
            detected: Some("WebP".into())
        }
    );
    let text = decode(b"hello, this is not a photo", &limits).unwrap_err();
    assert_eq!(text, PhotoError::UnsupportedFormat { detected: None });
    assert_eq!(
        text.to_string(),
        "the file is not a JPEG or PNG photo; convert it to JPEG or PNG and upload it again"
    );
}

#[test]
fn messages_say_what_is_wrong_and_what_to_do() {
    let too_large = PhotoError::TooLarge {
        bytes: 50 * 1024 * 1024,
        max: 40 * 1024 * 1024,
    };
    assert_eq!(
        too_large.to_string(),
        "the photo is 50.0 MiB (52428800 bytes), more than the limit of 40.0 MiB; \
         upload a smaller or more compressed file"
    );
    let side = PhotoError::SideTooLong {
        width: 20_000,
        height: 10,
        max: 12_000,
    };
    assert!(side.to_string().contains("20000×10"));
    assert!(side.to_string().contains("12000"));
    assert_eq!(
        PhotoError::Corrupt("unexpected end of file".into()).to_string(),
        "the photo is damaged or incomplete (unexpected end of file); \
         upload the original file again"
    );

    let warnings = [
        PhotoWarning::SixteenBit,
        PhotoWarning::Greyscale,
        PhotoWarning::Cmyk,
        PhotoWarning::Rotated { orientation: 6 },
        PhotoWarning::HasAlpha,
        PhotoWarning::NonSrgbProfile,
    ];
    for w in &warnings {
        let text = w.to_string();
        assert!(text.starts_with("The photo"), "{text}");
        assert!(text.ends_with('.'), "{text}");
    }
    assert_eq!(
        PhotoWarning::Rotated { orientation: 6 }.to_string(),
        "The photo's EXIF orientation 6 was applied: its pixels were rotated 90° clockwise \
         to display upright."
    );
    assert_eq!(PhotoFormat::Jpeg.to_string(), "JPEG");
    assert_eq!(PhotoFormat::Png.mime_type(), "image/png");
}

// ---------------------------------------------------------------------------------------
// Robustness and speed
// ---------------------------------------------------------------------------------------

/// Small real files of every kind `decode` handles, built once.
fn seeds() -> &'static [Vec<u8>] {
    static SEEDS: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    SEEDS.get_or_init(|| {
        let rgb: DynamicImage = varied_rgb(24, 18).into();
        let deep: ImageBuffer<Rgb<u16>, Vec<u16>> =
            ImageBuffer::from_fn(10, 6, |x, y| Rgb([x as u16 * 6000, y as u16 * 9000, 7]));
        vec![
            png_of(&rgb),
            png_of(&DynamicImage::ImageRgb16(deep)),
            png_of(&rgb.to_luma_alpha8().into()),
            png_with_metadata(&rgb, &identifying_fields(7), Some(b"desc Display P3")),
            jpeg_of(&rgb, 85),
            jpeg_of(&rgb.to_luma8().into(), 85),
            with_exif(&jpeg_of(&rgb, 60), &identifying_fields(5)),
            cmyk_jpeg(3, 2, |bx, by| [bx as u8 * 80, by as u8 * 120, 200, 255]),
        ]
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn decoding_damaged_files_never_panics(
        seed in 0..8usize,
        keep in 0.0f64..=1.0,
        edits in prop::collection::vec(
            (prop_oneof![0usize..64, any::<usize>()], any::<u8>()),
            0..6,
        ),
    ) {
        let mut bytes = seeds()[seed].clone();
        for (at, value) in edits {
            let at = at % bytes.len();
            bytes[at] = value;
        }
        bytes.truncate((bytes.len() as f64 * keep) as usize);
        // Small limits, as a hostile upload meets them, keep mutated headers cheap.
        let limits = PhotoLimits {
            max_pixels: 1_000_000,
            max_side: 4_000,
            ..PhotoLimits::default()
        };
        if let Ok(photo) = decode(&bytes, &limits) {
            let n = photo.image.width() as usize * photo.image.height() as usize;
            prop_assert_eq!(photo.image.to_linear().pixels.len(), n);
            prop_assert!(n as u64 <= limits.max_pixels);
        }
        let _ = strip_metadata(&bytes, &limits);
    }
}

#[test]
fn decoding_a_12_megapixel_jpeg_is_quick() {
    let (w, h) = (4000, 3000);
    let photo = RgbImage::from_fn(w, h, |x, y| {
        // Gradients plus fine texture, so the entropy decoder has real work.
        let texture = ((x * 7) ^ (y * 13)) as u8 & 0x1F;
        Rgb([
            (x * 200 / w) as u8 + texture,
            (y * 200 / h) as u8 + texture / 2,
            120u8.wrapping_add(texture),
        ])
    });
    let jpeg = jpeg_of(&photo.into(), 90);
    let started = Instant::now();
    let decoded = decoded(&jpeg);
    let elapsed = started.elapsed();
    eprintln!(
        "decoding a {w}×{h} JPEG ({:.1} MB) took {:.0} ms",
        jpeg.len() as f64 / 1e6,
        elapsed.as_secs_f64() * 1e3
    );
    assert_eq!((decoded.image.width(), decoded.image.height()), (w, h));
    assert_eq!(decoded.image.depth(), BitDepth::Eight);
}

#[test]
fn a_truncated_jpeg_is_corrupt_wherever_it_is_cut() {
    let jpeg = jpeg_of(&DynamicImage::ImageRgb8(varied_rgb(96, 64)), 90);
    // Whole, with bytes after the end-of-image marker (as some cameras append): fine.
    assert!(decode(&jpeg, &PhotoLimits::default()).is_ok());
    let mut trailer = jpeg.clone();
    trailer.extend_from_slice(b"\0\0vendor trailer");
    assert!(decode(&trailer, &PhotoLimits::default()).is_ok());
    // Cut anywhere after the header — inside a segment or inside the scan: corrupt.
    for keep in [0.1, 0.3, 0.5, 0.9, 0.99] {
        let cut = &jpeg[..(jpeg.len() as f64 * keep) as usize];
        match decode(cut, &PhotoLimits::default()) {
            Err(PhotoError::Corrupt(_)) => {}
            other => panic!("cut at {keep}: {other:?}"),
        }
    }
}

#[test]
fn an_upright_jpeg_is_stripped_losslessly_and_keeps_its_compressed_data() {
    let jpeg = jpeg_of(&smooth_rgb(96, 64).into(), 90);
    let tagged = with_exif(&jpeg, &identifying_fields(1));
    let mut tagged = tagged;
    tagged.extend_from_slice(b"trailer: serial 1234");
    let clean = facefit_core::photo::sanitise(&tagged, &PhotoLimits::default()).unwrap();
    assert_eq!(
        clean.metadata.make.as_deref(),
        Some("Acme"),
        "read from the original"
    );
    for needle in [&b"Exif"[..], b"Acme", b"serial"] {
        assert!(!clean.bytes.windows(needle.len()).any(|w| w == needle));
    }
    // The encoder's own file (no metadata) is exactly what remains.
    assert_eq!(clean.bytes, jpeg);
    assert_eq!(decoded(&clean.bytes).image, decoded(&tagged).image);
    assert_eq!((clean.width, clean.height), (96, 64));
}

#[test]
fn dimensions_come_from_the_header_alone() {
    let image = DynamicImage::ImageRgb8(varied_rgb(37, 23));
    assert_eq!(dimensions(&jpeg_of(&image, 90)), Some((37, 23)));
    assert_eq!(dimensions(&png_of(&image)), Some((37, 23)));
    // A header claiming 30000 × 30000 over a few bytes of pixels: read, not decoded.
    assert_eq!(
        dimensions(&png_claiming(30_000, 30_000)),
        Some((30_000, 30_000))
    );
    assert_eq!(
        dimensions(&jpeg_claiming(&jpeg_of(&image, 90), 4000, 3000)),
        Some((4000, 3000))
    );
    for junk in [&b""[..], b"GIF89a", b"\x89PNG\r\n\x1a\n"] {
        assert_eq!(dimensions(junk), None);
    }
}

#[test]
fn decode_many_keeps_the_order_and_names_the_first_photo_at_fault() {
    let photos: Vec<Vec<u8>> = (0..5u32)
        .map(|i| {
            let image = DynamicImage::ImageRgb8(varied_rgb(20 + 3 * i, 10 + i));
            if i % 2 == 0 {
                jpeg_of(&image, 90)
            } else {
                png_of(&image)
            }
        })
        .collect();
    let one_by_one: Vec<Photo> = photos.iter().map(|b| decoded(b)).collect();
    let largest = 32 * 14;
    // All in one group, two or so per group, one per group.
    for max_pixels in [50_000_000, 2 * largest, largest] {
        let limits = PhotoLimits {
            max_pixels,
            ..PhotoLimits::default()
        };
        let many = decode_many(5, &limits, |i| Ok::<_, ()>(photos[i].clone())).unwrap();
        assert_eq!(many, one_by_one, "{max_pixels} pixels per group");
    }
    let limits = PhotoLimits::default();
    // Photo 1 is empty (its header does not read, so it makes a group alone) and photo 2
    // cannot be read: photo 1's group is still to be decoded when the read fails, and its
    // fault comes first.
    let read = |i: usize| match i {
        1 => Ok(Vec::new()),
        2 => Err("unreadable"),
        _ => Ok(photos[i].clone()),
    };
    assert!(matches!(
        decode_many(5, &limits, read),
        Err(ManyError::Decode {
            at: 1,
            error: PhotoError::Empty
        })
    ));
    // Photo 1 is truncated (its header reads, so it shares a group with photos 0 and 2)
    // and photo 3 cannot be read: photo 1 is named.
    let truncated = photos[0][..photos[0].len() - 2].to_vec();
    let read = |i: usize| match i {
        1 => Ok(truncated.clone()),
        3 => Err("unreadable"),
        _ => Ok(photos[i].clone()),
    };
    assert!(matches!(
        decode_many(5, &limits, read),
        Err(ManyError::Decode {
            at: 1,
            error: PhotoError::Corrupt(_)
        })
    ));
    let read = |i: usize| {
        if i == 3 {
            Err("unreadable")
        } else {
            Ok(photos[i].clone())
        }
    };
    assert!(matches!(
        decode_many(5, &limits, read),
        Err(ManyError::Read {
            at: 3,
            error: "unreadable"
        })
    ));
    // A decompression bomb's header counts as its size, so it is decoded (refused) alone.
    let read = |i: usize| {
        Ok::<_, ()>(if i == 4 {
            png_claiming(30_000, 30_000)
        } else {
            photos[i].clone()
        })
    };
    assert!(matches!(
        decode_many(5, &limits, read),
        Err(ManyError::Decode {
            at: 4,
            error: PhotoError::TooManyPixels { .. }
        })
    ));
}
