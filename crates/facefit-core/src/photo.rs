//! What a photo's EXIF metadata says about its camera (SPEC §5.2): the focal length in
//! pixels, the orientation, and which camera took it (to decide whether views share a
//! focal length). Parses bytes only; reading and re-encoding photos (which strips the
//! metadata, as biometric data should be) is the shell's business.

use exif::{Exif, In, Tag, Value};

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

#[cfg(test)]
mod tests {
    use super::*;
    use exif::{Field, Rational};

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
