//! The muscle set of SPEC §7.3, defined relative to the `facefit48` landmarks so that it
//! lands on any head that has them: the default template, a template imported with the
//! same scheme, or a fitted head (the template's bindings evaluated on its positions).
//!
//! Each muscle end is a landmark plus an offset in millimetres, designed on the default
//! (ICT FaceKit) head for the subject's left side; the right side mirrors it. On another
//! head the offsets are turned into that head's landmark frame and scaled by its eye span,
//! so a muscle keeps its place relative to the features around it.

use nalgebra::{Matrix3, Point3, Unit, Vector3};

use super::muscle::{Jaw, LinearMuscle, Sphincter};
use crate::deform::{DeformConfig, RegionWeights};
use crate::regions::Region;
use crate::template::{PartKind, Template};

/// The landmark scheme the muscle set is defined on.
pub const SCHEME: &str = "facefit48";

/// Eye span (outer canthi, mm) of the head the offsets were designed on.
const DESIGN_EYE_SPAN_MM: f64 = 89.2;

/// A muscle end: a landmark (left-side name for bilateral muscles) and an offset in mm.
#[derive(Debug, Clone, Copy)]
struct Anchor(&'static str, [f64; 3]);

/// One linear muscle of the set (left side; bilateral muscles get a mirrored right twin).
#[derive(Debug, Clone, Copy)]
struct MuscleDef {
    name: &'static str,
    insertion: Anchor,
    attachment: Anchor,
    /// `Rs` and `Rf` as multiples of the muscle's length.
    fall: (f64, f64),
    zone_deg: f64,
    clamp: f64,
}

/// The linear muscles, after Parke–Waters' `muscle.dat` (SPEC §7.3), placed by hand on
/// the default head against its landmarks. `Rs` sits a little before the insertion and
/// `Rf` beyond it, so the skin round the insertion moves most and the effect dies out
/// smoothly past it.
const MUSCLES: [MuscleDef; 9] = [
    MuscleDef {
        name: "zygomatic_major",
        insertion: Anchor("mouth_corner_l", [5.0, 1.0, -4.0]),
        attachment: Anchor("cheekbone_l", [14.0, -3.0, -14.0]),
        fall: (0.75, 1.35),
        zone_deg: 40.0,
        clamp: 1.0,
    },
    MuscleDef {
        name: "depressor_anguli_oris",
        insertion: Anchor("mouth_corner_l", [3.0, -2.0, -2.0]),
        attachment: Anchor("jawline_l", [-6.0, -8.0, 8.0]),
        fall: (0.75, 1.4),
        zone_deg: 45.0,
        clamp: 1.0,
    },
    MuscleDef {
        name: "frontalis_inner",
        insertion: Anchor("brow_inner_l", [1.0, 4.0, -1.0]),
        attachment: Anchor("hairline_mid", [13.0, 12.0, -10.0]),
        fall: (0.8, 1.5),
        zone_deg: 35.0,
        clamp: 1.5,
    },
    MuscleDef {
        name: "frontalis_major",
        insertion: Anchor("brow_mid_l", [0.0, 4.0, -1.0]),
        attachment: Anchor("brow_mid_l", [0.0, 40.0, -18.0]),
        fall: (0.8, 1.5),
        zone_deg: 40.0,
        clamp: 1.0,
    },
    MuscleDef {
        name: "frontalis_outer",
        insertion: Anchor("brow_outer_l", [-3.0, 4.0, 1.0]),
        attachment: Anchor("temple_l", [3.0, 22.0, -10.0]),
        fall: (0.8, 1.5),
        zone_deg: 40.0,
        clamp: 1.5,
    },
    MuscleDef {
        name: "levator_labii_superioris",
        insertion: Anchor("upper_lip_l", [7.0, -2.0, -4.0]),
        attachment: Anchor("lower_lid_l", [0.0, -16.0, -6.0]),
        fall: (0.75, 1.3),
        zone_deg: 30.0,
        clamp: 1.5,
    },
    MuscleDef {
        name: "levator_labii_alaeque_nasi",
        insertion: Anchor("alar_l", [2.0, -1.0, -1.0]),
        attachment: Anchor("eye_inner_l", [-7.0, -3.0, 9.0]),
        fall: (0.75, 1.3),
        zone_deg: 30.0,
        clamp: 1.0,
    },
    MuscleDef {
        name: "corrugator",
        insertion: Anchor("brow_mid_l", [-6.0, 2.0, 3.0]),
        attachment: Anchor("nasion", [5.0, 14.0, 0.0]),
        fall: (0.75, 1.4),
        zone_deg: 45.0,
        clamp: 1.5,
    },
    MuscleDef {
        name: "secondary_frontalis",
        insertion: Anchor("brow_inner_l", [2.0, -1.0, 0.0]),
        attachment: Anchor("brow_inner_l", [-2.0, 22.0, -4.0]),
        fall: (0.75, 1.5),
        zone_deg: 45.0,
        clamp: 1.0,
    },
];

/// The names of the linear muscles (each has `_l` and `_r` instances in a [`Rig`]).
pub fn muscle_names() -> impl Iterator<Item = &'static str> {
    MUSCLES.iter().map(|m| m.name)
}

/// Why a rig cannot be built on a head.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigError {
    #[error("the template has no {SCHEME} landmarks, which the muscles are defined on")]
    NoScheme,
    #[error("the template has no landmark {0:?}")]
    MissingLandmark(&'static str),
    #[error("{positions} positions given for a template with {expected}")]
    PositionCount { positions: usize, expected: usize },
    #[error("the head's landmarks give no usable frame (eye span {eye_span_m} m)")]
    DegenerateFrame { eye_span_m: f64 },
    #[error("region weights were computed for another template")]
    WeightsMismatch,
}

/// The muscles, sphincter and jaw placed on one head.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    /// Left then right instance of each muscle of [`muscle_names`]: `zygomatic_major_l`, …
    pub linear: Vec<LinearMuscle>,
    pub sphincter: Sphincter,
    pub jaw: Jaw,
    /// 1 on the skin, 0 elsewhere: muscles move skin, not eyes, teeth or the mouth's
    /// inside.
    pub mobility: Vec<f32>,
}

/// Orthonormal landmark frame of a head (columns: towards the subject's left, up,
/// forward) and its eye span.
#[derive(Debug, Clone, Copy)]
struct Frame {
    axes: Matrix3<f64>,
    eye_span: f64,
}

impl Rig {
    /// Places the muscle set on `positions` (one per template position: the template's
    /// own or a fitted head's). `weights` are the template's region weights; the jaw's
    /// rotation fades across the lower jaw's borders with them.
    pub fn build(
        template: &Template,
        weights: &RegionWeights,
        positions: &[Point3<f64>],
    ) -> Result<Rig, RigError> {
        let expected = template.mesh.positions.len();
        if positions.len() != expected {
            return Err(RigError::PositionCount {
                positions: positions.len(),
                expected,
            });
        }
        let binding = template.scheme(SCHEME).ok_or(RigError::NoScheme)?;
        let index = |name: &'static str| {
            binding
                .scheme
                .landmarks
                .iter()
                .position(|l| l.name == name)
                .ok_or(RigError::MissingLandmark(name))
        };
        let at =
            |i: usize, on: &[Point3<f64>]| template.surface_point_on(binding.bindings[i].point, on);
        let landmark = |name: &'static str, on: &[Point3<f64>]| Ok(at(index(name)?, on));
        let frame = |on: &[Point3<f64>]| -> Result<Frame, RigError> {
            let (l, r) = (landmark("eye_outer_l", on)?, landmark("eye_outer_r", on)?);
            let up = landmark("nasion", on)? - landmark("menton", on)?;
            let span = l - r;
            let eye_span = span.norm();
            let ex = span / eye_span;
            let ey = (up - ex * ex.dot(&up)).normalize();
            let axes = Matrix3::from_columns(&[ex, ey, ex.cross(&ey)]);
            if !(eye_span > 1e-4 && axes.iter().all(|v| v.is_finite())) {
                return Err(RigError::DegenerateFrame {
                    eye_span_m: eye_span,
                });
            }
            Ok(Frame { axes, eye_span })
        };
        let design = frame(&template.mesh.positions)?;
        let head = frame(positions)?;
        // Design-space millimetres → this head's metres.
        let scale = head.eye_span / (DESIGN_EYE_SPAN_MM * 1e-3) * 1e-3;
        let map = head.axes * design.axes.transpose() * scale;
        let place = |Anchor(name, offset): Anchor, right: bool| -> Result<Point3<f64>, RigError> {
            // The right side: the landmark's mirror twin (midline ones are their own) and
            // the offset mirrored in x.
            let mut i = index(name)?;
            let mut offset = Vector3::from(offset);
            if right {
                i = binding.scheme.landmarks[i].mirror.unwrap_or(i);
                offset.x = -offset.x;
            }
            Ok(at(i, positions) + map * offset)
        };

        let mut linear = Vec::with_capacity(2 * MUSCLES.len());
        for def in &MUSCLES {
            for (right, side) in [(false, "l"), (true, "r")] {
                let attachment = place(def.attachment, right)?;
                let insertion = place(def.insertion, right)?;
                let length = (insertion - attachment).norm();
                linear.push(LinearMuscle {
                    name: format!("{}_{side}", def.name),
                    attachment,
                    insertion,
                    fall_start: def.fall.0 * length,
                    fall_finish: def.fall.1 * length,
                    zone_deg: def.zone_deg,
                    clamp: def.clamp,
                });
            }
        }

        let (corner_l, corner_r) = (
            landmark("mouth_corner_l", positions)?,
            landmark("mouth_corner_r", positions)?,
        );
        let (upper, lower) = (
            landmark("upper_lip_mid", positions)?,
            landmark("lower_lip_mid", positions)?,
        );
        let semi_x = 1.25 * (corner_l - corner_r).norm() / 2.0;
        let sphincter = Sphincter {
            name: "orbicularis_oris".into(),
            centre: nalgebra::center(&upper, &lower),
            axes: head.axes.transpose(),
            semi_x,
            semi_y: 0.9 * (upper - lower).norm(),
            depth: 0.6 * semi_x,
            push: 0.3,
            clamp: 1.0,
        };

        // The jaw joints sit about a centimetre in front of the tragi.
        let tragi = nalgebra::center(
            &landmark("tragus_l", positions)?,
            &landmark("tragus_r", positions)?,
        );
        let jaw = Jaw {
            pivot: tragi + map * Vector3::new(0.0, -4.0, 10.0),
            axis: Unit::new_normalize(head.axes.column(0).into_owned()),
            weights: lower_jaw_weights(template, weights)?,
            clamp_deg: 30.0,
        };

        let mut mobility = vec![0.0f32; expected];
        for (part, kind) in template.mesh.parts.iter().zip(&template.part_kinds) {
            if *kind == PartKind::Skin {
                for t in part.triangles.clone() {
                    for v in template.mesh.triangles[t] {
                        mobility[template.mesh.vertex_position[v as usize] as usize] = 1.0;
                    }
                }
            }
        }
        Ok(Rig {
            linear,
            sphincter,
            jaw,
            mobility,
        })
    }

    /// The muscle named `name` (`zygomatic_major_l`, …).
    pub fn muscle(&self, name: &str) -> Option<&LinearMuscle> {
        self.linear.iter().find(|m| m.name == name)
    }
}

/// The lower jaw's soft weight per position (the deformation's blending band, so the jaw
/// fades out over the same distance as a deformation of the lower jaw would).
fn lower_jaw_weights(template: &Template, weights: &RegionWeights) -> Result<Vec<f32>, RigError> {
    let config = DeformConfig::default();
    let w = weights
        .region_weight(template, Region::LowerJaw, config.band, config.rest_band)
        .ok_or(RigError::WeightsMismatch)?;
    Ok(w.into_iter().map(|x| x as f32).collect())
}
