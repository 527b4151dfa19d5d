//! Landmark schemes: the named 2D/3D points a client marks on photos and a template
//! binds to its surface.
//!
//! Two schemes are built in:
//! - `facefit48`, the paper's 48 feature points (docs: SPEC §0), named in snake_case,
//!   each with an anatomical description and one of the 8 functional regions. It includes
//!   profile points (tragus, ear top, nasion, pronasale, subnasale, pogonion, menton) so
//!   that profile photos constrain depth.
//! - `ibug68`, the Multi-PIE / iBUG 300-W order produced by dlib and face-alignment,
//!   named by 0-based index (`"0"` … `"67"`). Points 0–16 trace the jaw *silhouette*,
//!   which slides over the surface as the head turns: they are flagged
//!   [`LandmarkDef::silhouette`] and are not fixed surface points in non-frontal views.
//!
//! "Left" and "right" are always the subject's own.

use crate::regions::Region;

/// One of the five photo views a fit uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum View {
    Front,
    /// Camera 45° to the subject's left (shows the left side of the face).
    Left45,
    /// Camera 45° to the subject's right.
    Right45,
    /// Camera 90° to the subject's left.
    LeftProfile,
    /// Camera 90° to the subject's right.
    RightProfile,
}

impl View {
    pub const ALL: [View; 5] = [
        View::Front,
        View::Left45,
        View::Right45,
        View::LeftProfile,
        View::RightProfile,
    ];

    /// Wire name (`front`, `left_45`, …), as used in fit requests.
    pub fn name(self) -> &'static str {
        match self {
            View::Front => "front",
            View::Left45 => "left_45",
            View::Right45 => "right_45",
            View::LeftProfile => "left_profile",
            View::RightProfile => "right_profile",
        }
    }

    pub fn from_name(name: &str) -> Option<View> {
        View::ALL.into_iter().find(|v| v.name() == name)
    }

    /// Nominal yaw of the camera around the head's vertical axis, in degrees; positive
    /// toward the subject's left (+X in facefit's head frame).
    pub fn nominal_yaw_deg(self) -> f64 {
        match self {
            View::Front => 0.0,
            View::Left45 => 45.0,
            View::Right45 => -45.0,
            View::LeftProfile => 90.0,
            View::RightProfile => -90.0,
        }
    }

    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

/// A set of views, as a bit mask (bit i = `View::ALL[i]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub struct ViewSet(pub u8);

impl ViewSet {
    pub fn contains(self, v: View) -> bool {
        self.0 & v.bit() != 0
    }
    pub fn insert(&mut self, v: View) {
        self.0 |= v.bit();
    }
    pub fn iter(self) -> impl Iterator<Item = View> {
        View::ALL.into_iter().filter(move |v| self.contains(*v))
    }
}

/// A landmark of a scheme, independent of any template.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkDef {
    pub name: String,
    pub description: String,
    pub region: Region,
    /// Index (in the same scheme) of the mirror-image landmark; `None` on the midline.
    pub mirror: Option<usize>,
    /// A contour point that follows the silhouette as the head turns (ibug68 jaw).
    pub silhouette: bool,
}

/// A named, ordered list of landmarks.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkScheme {
    pub name: &'static str,
    pub description: &'static str,
    pub landmarks: Vec<LandmarkDef>,
}

impl LandmarkScheme {
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.landmarks.iter().position(|l| l.name == name)
    }
}

/// Names of the built-in schemes.
pub const SCHEMES: [&str; 2] = ["facefit48", "ibug68"];

/// A built-in scheme by name.
pub fn scheme(name: &str) -> Option<LandmarkScheme> {
    match name {
        "facefit48" => Some(facefit48()),
        "ibug68" => Some(ibug68()),
        _ => None,
    }
}

/// The paper's 48 feature points: forehead 6, each eye 7, nose 6, each cheek 4, upper
/// jaw 6, lower jaw 8 (SPEC §0, with the cheek points chosen to be visible in profile).
pub fn facefit48() -> LandmarkScheme {
    use Region::*;
    // (name, region, description). `_l`/`_r` pairs are mirrored automatically.
    const POINTS: [(&str, Region, &str); 48] = [
        (
            "hairline_mid",
            Forehead,
            "trichion: the hairline on the midline",
        ),
        (
            "forehead_centre",
            Forehead,
            "midline of the forehead, halfway between the brows and the hairline",
        ),
        (
            "forehead_l",
            Forehead,
            "forehead above the middle of the left brow, at forehead_centre height",
        ),
        (
            "forehead_r",
            Forehead,
            "forehead above the middle of the right brow, at forehead_centre height",
        ),
        (
            "temple_l",
            Forehead,
            "frontotemporale: the left temple at the hairline, above the outer brow",
        ),
        (
            "temple_r",
            Forehead,
            "frontotemporale: the right temple at the hairline, above the outer brow",
        ),
        (
            "brow_inner_l",
            LeftEye,
            "inner (medial) end of the left eyebrow",
        ),
        (
            "brow_mid_l",
            LeftEye,
            "highest point of the left eyebrow arch",
        ),
        (
            "brow_outer_l",
            LeftEye,
            "outer (lateral) end of the left eyebrow",
        ),
        (
            "eye_inner_l",
            LeftEye,
            "endocanthion: inner corner of the left eye",
        ),
        (
            "eye_outer_l",
            LeftEye,
            "exocanthion: outer corner of the left eye",
        ),
        (
            "upper_lid_l",
            LeftEye,
            "middle of the left upper eyelid margin",
        ),
        (
            "lower_lid_l",
            LeftEye,
            "middle of the left lower eyelid margin",
        ),
        (
            "brow_inner_r",
            RightEye,
            "inner (medial) end of the right eyebrow",
        ),
        (
            "brow_mid_r",
            RightEye,
            "highest point of the right eyebrow arch",
        ),
        (
            "brow_outer_r",
            RightEye,
            "outer (lateral) end of the right eyebrow",
        ),
        (
            "eye_inner_r",
            RightEye,
            "endocanthion: inner corner of the right eye",
        ),
        (
            "eye_outer_r",
            RightEye,
            "exocanthion: outer corner of the right eye",
        ),
        (
            "upper_lid_r",
            RightEye,
            "middle of the right upper eyelid margin",
        ),
        (
            "lower_lid_r",
            RightEye,
            "middle of the right lower eyelid margin",
        ),
        (
            "nasion",
            Nose,
            "nasion: deepest point of the nasal bridge between the eyes",
        ),
        ("nose_bridge", Nose, "middle of the nasal dorsum"),
        ("pronasale", Nose, "pronasale: tip of the nose"),
        (
            "alar_l",
            Nose,
            "left nostril wing (ala) where it meets the upper lip",
        ),
        (
            "alar_r",
            Nose,
            "right nostril wing (ala) where it meets the upper lip",
        ),
        (
            "subnasale",
            Nose,
            "subnasale: where the columella meets the upper lip",
        ),
        (
            "cheekbone_l",
            LeftCheek,
            "left malar prominence, below the outer eye corner",
        ),
        (
            "tragus_l",
            LeftCheek,
            "tragion: the left tragus, in front of the ear canal",
        ),
        (
            "ear_top_l",
            LeftCheek,
            "otobasion superius: where the top of the left ear joins the head",
        ),
        (
            "jaw_angle_l",
            LeftCheek,
            "gonion: the angle of the mandible on the left",
        ),
        (
            "cheekbone_r",
            RightCheek,
            "right malar prominence, below the outer eye corner",
        ),
        (
            "tragus_r",
            RightCheek,
            "tragion: the right tragus, in front of the ear canal",
        ),
        (
            "ear_top_r",
            RightCheek,
            "otobasion superius: where the top of the right ear joins the head",
        ),
        (
            "jaw_angle_r",
            RightCheek,
            "gonion: the angle of the mandible on the right",
        ),
        (
            "mouth_corner_l",
            UpperJaw,
            "cheilion: the left corner of the mouth",
        ),
        (
            "mouth_corner_r",
            UpperJaw,
            "cheilion: the right corner of the mouth",
        ),
        (
            "upper_lip_mid",
            UpperJaw,
            "labrale superius: middle of the upper lip's vermilion border",
        ),
        ("upper_lip_l", UpperJaw, "left peak of the cupid's bow"),
        ("upper_lip_r", UpperJaw, "right peak of the cupid's bow"),
        (
            "philtrum",
            UpperJaw,
            "middle of the philtrum, between subnasale and the upper lip",
        ),
        (
            "lower_lip_mid",
            LowerJaw,
            "labrale inferius: middle of the lower lip's vermilion border",
        ),
        (
            "lower_lip_l",
            LowerJaw,
            "lower lip border below the left cupid's-bow peak",
        ),
        (
            "lower_lip_r",
            LowerJaw,
            "lower lip border below the right cupid's-bow peak",
        ),
        (
            "pogonion",
            LowerJaw,
            "pogonion: the most anterior point of the chin",
        ),
        ("menton", LowerJaw, "menton: the lowest point of the chin"),
        (
            "jawline_l",
            LowerJaw,
            "middle of the left jawline, between chin and jaw angle",
        ),
        (
            "jawline_r",
            LowerJaw,
            "middle of the right jawline, between chin and jaw angle",
        ),
        (
            "under_chin",
            LowerJaw,
            "cervical point: where the underside of the chin meets the neck",
        ),
    ];
    let mut landmarks: Vec<LandmarkDef> = POINTS
        .iter()
        .map(|&(name, region, description)| LandmarkDef {
            name: name.to_string(),
            description: description.to_string(),
            region,
            mirror: None,
            silhouette: false,
        })
        .collect();
    link_mirrors(&mut landmarks, |name| {
        name.strip_suffix("_l")
            .map(|stem| format!("{stem}_r"))
            .or_else(|| name.strip_suffix("_r").map(|stem| format!("{stem}_l")))
    });
    LandmarkScheme {
        name: "facefit48",
        description: "the paper's 48 feature points in 8 functional regions, with profile points",
        landmarks,
    }
}

/// The 68-point iBUG 300-W / Multi-PIE scheme, named "0" … "67".
pub fn ibug68() -> LandmarkScheme {
    use Region::*;
    let mut landmarks = Vec::with_capacity(68);
    for i in 0..68usize {
        // Index ranges of the iBUG layout; image-left points are the subject's right.
        let (region, description) = match i {
            0..=3 => (
                RightCheek,
                format!("jaw contour {i} (subject's right, ear to jaw angle)"),
            ),
            4..=12 => (LowerJaw, format!("jaw contour {i} (jawline and chin)")),
            13..=16 => (
                LeftCheek,
                format!("jaw contour {i} (subject's left, jaw angle to ear)"),
            ),
            17..=21 => (
                RightEye,
                format!("right eyebrow, point {} of 5 from the outer end", i - 16),
            ),
            22..=26 => (
                LeftEye,
                format!("left eyebrow, point {} of 5 from the inner end", i - 21),
            ),
            27..=30 => (
                Nose,
                format!(
                    "nose bridge, point {} of 4 from the nasion to the tip",
                    i - 26
                ),
            ),
            31..=35 => (
                Nose,
                format!("nose base, point {} of 5 from right to left", i - 30),
            ),
            36..=41 => (
                RightEye,
                format!(
                    "right eye contour, point {} of 6 from the outer corner",
                    i - 35
                ),
            ),
            42..=47 => (
                LeftEye,
                format!(
                    "left eye contour, point {} of 6 from the inner corner",
                    i - 41
                ),
            ),
            48..=54 => (
                UpperJaw,
                format!(
                    "outer lip contour, upper, point {} of 7 from the right corner",
                    i - 47
                ),
            ),
            55..=59 => (
                LowerJaw,
                format!(
                    "outer lip contour, lower, point {} of 5 from the left",
                    i - 54
                ),
            ),
            60..=64 => (
                UpperJaw,
                format!(
                    "inner lip contour, upper, point {} of 5 from the right corner",
                    i - 59
                ),
            ),
            _ => (
                LowerJaw,
                format!(
                    "inner lip contour, lower, point {} of 3 from the left",
                    i - 64
                ),
            ),
        };
        landmarks.push(LandmarkDef {
            name: i.to_string(),
            description,
            region,
            mirror: None,
            silhouette: i <= 16,
        });
    }
    link_mirrors(&mut landmarks, |name| {
        let i: usize = name.parse().ok()?;
        Some(ibug68_mirror(i).to_string())
    });
    LandmarkScheme {
        name: "ibug68",
        description: "iBUG 300-W / Multi-PIE 68-point order (dlib, face-alignment); names are 0-based indices",
        landmarks,
    }
}

/// The mirror partner of iBUG point `i` (points on the midline are their own mirror).
pub fn ibug68_mirror(i: usize) -> usize {
    match i {
        0..=16 => 16 - i,
        17..=26 => 43 - i,
        27..=30 => i,
        31..=35 => 66 - i,
        // Eyes: the contours run clockwise in the image, so 36↔45, 37↔44, 38↔43,
        // 39↔42, 40↔47, 41↔46.
        36..=39 => 81 - i,
        40 | 41 => 87 - i,
        42..=45 => 81 - i,
        46 | 47 => 87 - i,
        48..=54 => 102 - i,
        55..=59 => 114 - i,
        60..=64 => 124 - i,
        65..=67 => 132 - i,
        _ => i,
    }
}

/// Sets each landmark's mirror partner; a midline landmark (its own mirror image) has none.
fn link_mirrors(landmarks: &mut [LandmarkDef], partner: impl Fn(&str) -> Option<String>) {
    for i in 0..landmarks.len() {
        if let Some(p) = partner(&landmarks[i].name) {
            landmarks[i].mirror = landmarks
                .iter()
                .position(|l| l.name == p)
                .filter(|&m| m != i);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn facefit48_has_the_paper_region_counts() {
        let s = facefit48();
        assert_eq!(s.landmarks.len(), 48);
        let count = |r| s.landmarks.iter().filter(|l| l.region == r).count();
        assert_eq!(count(Region::Forehead), 6);
        assert_eq!(count(Region::LeftEye), 7);
        assert_eq!(count(Region::RightEye), 7);
        assert_eq!(count(Region::Nose), 6);
        assert_eq!(count(Region::LeftCheek), 4);
        assert_eq!(count(Region::RightCheek), 4);
        assert_eq!(count(Region::UpperJaw), 6);
        assert_eq!(count(Region::LowerJaw), 8);
        assert_eq!(count(Region::Rest), 0);
    }

    #[test]
    fn names_are_unique_snake_case_and_mirrors_are_symmetric() {
        for s in [facefit48(), ibug68()] {
            let mut names: Vec<_> = s.landmarks.iter().map(|l| l.name.as_str()).collect();
            names.sort();
            names.dedup();
            assert_eq!(names.len(), s.landmarks.len(), "{}", s.name);
            for (i, l) in s.landmarks.iter().enumerate() {
                assert!(
                    l.name
                        .chars()
                        .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
                );
                if let Some(m) = l.mirror {
                    assert_eq!(s.landmarks[m].mirror, Some(i), "{} {}", s.name, l.name);
                    assert_eq!(s.landmarks[m].region.mirror(), l.region);
                }
            }
        }
    }

    #[test]
    fn ibug68_names_are_indices_and_jaw_is_silhouette() {
        let s = ibug68();
        for (i, l) in s.landmarks.iter().enumerate() {
            assert_eq!(l.name, i.to_string());
            assert_eq!(l.silhouette, i <= 16);
            let midline = [8, 27, 28, 29, 30, 33, 51, 57, 62, 66].contains(&i);
            assert_eq!(l.mirror.is_none(), midline, "{i}");
        }
        assert_eq!(ibug68_mirror(36), 45);
        assert_eq!(ibug68_mirror(41), 46);
        assert_eq!(ibug68_mirror(48), 54);
        assert_eq!(ibug68_mirror(57), 57);
        assert_eq!(ibug68_mirror(67), 65);
    }

    #[test]
    fn views_round_trip_their_names() {
        for v in View::ALL {
            assert_eq!(View::from_name(v.name()), Some(v));
        }
        let mut set = ViewSet::default();
        set.insert(View::LeftProfile);
        assert!(set.contains(View::LeftProfile) && !set.contains(View::Front));
        assert_eq!(set.iter().collect::<Vec<_>>(), vec![View::LeftProfile]);
    }
}
