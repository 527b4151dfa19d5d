//! Expressions (SPEC §7): Waters' muscles on a head drive the six basic expressions, and
//! the template's ARKit-style blendshapes are carried onto a fitted head. Both become
//! glTF morph targets.
//!
//! - [`muscle`]: the linear muscle, the sphincter and the jaw, each a displacement field
//!   computed from the neutral positions;
//! - [`rig`]: the muscle set placed on a head from its `facefit48` landmarks;
//! - [`transfer`]: blendshape transfer by the local rotation and scale of the fit.

pub mod muscle;
pub mod rig;
pub mod transfer;

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use crate::deform::RegionWeights;
use crate::gltf::MorphAnimation;
use crate::mesh::{Mesh, MorphTarget};
use crate::template::{ShapeSet, Template};

pub use rig::{Rig, RigError};
pub use transfer::{LocalTransforms, ShapeNames, arkit_name, transfer_shapes};

/// The six basic expressions, in the order their morph targets are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expression {
    Happiness,
    Sadness,
    Anger,
    Fear,
    Surprise,
    Disgust,
}

/// Contractions of one expression: bilateral linear muscles (by their side-less name in
/// [`rig::muscle_names`]), the orbicularis oris, and the jaw's opening in degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Activation {
    pub muscles: &'static [(&'static str, f64)],
    pub sphincter: f64,
    pub jaw_deg: f64,
}

impl Expression {
    pub const ALL: [Expression; 6] = [
        Expression::Happiness,
        Expression::Sadness,
        Expression::Anger,
        Expression::Fear,
        Expression::Surprise,
        Expression::Disgust,
    ];

    /// The morph target name (a contract: clients look targets up by it).
    pub fn name(self) -> &'static str {
        match self {
            Expression::Happiness => "happiness",
            Expression::Sadness => "sadness",
            Expression::Anger => "anger",
            Expression::Fear => "fear",
            Expression::Surprise => "surprise",
            Expression::Disgust => "disgust",
        }
    }

    /// The default contractions: SPEC §7.4's FACS-derived table (action units in the
    /// comments), tuned by looking at front renders of the default head.
    pub fn activation(self) -> Activation {
        match self {
            // AU6 + AU12: cheek raiser, lip-corner puller.
            Expression::Happiness => Activation {
                muscles: &[("zygomatic_major", 1.0), ("levator_labii_superioris", 0.2)],
                sphincter: 0.0,
                jaw_deg: 2.0,
            },
            // AU1 + AU4 + AU15: inner brow raiser, brow lowerer, lip-corner depressor.
            Expression::Sadness => Activation {
                muscles: &[
                    ("depressor_anguli_oris", 0.8),
                    ("frontalis_inner", 0.8),
                    ("corrugator", 0.5),
                    ("secondary_frontalis", 0.3),
                ],
                sphincter: 0.0,
                jaw_deg: 0.0,
            },
            // AU4 + AU5 + AU7 + AU23: brow lowerer, lid tightener, lip tightener.
            Expression::Anger => Activation {
                muscles: &[
                    ("depressor_anguli_oris", 0.4),
                    ("levator_labii_superioris", 0.3),
                    ("levator_labii_alaeque_nasi", 0.2),
                    ("corrugator", 1.0),
                ],
                sphincter: 0.5,
                jaw_deg: 0.0,
            },
            // AU1 + AU2 + AU4 + AU5 + AU20 + AU26: brows up and drawn together, lips
            // stretched, jaw dropped.
            Expression::Fear => Activation {
                muscles: &[
                    ("depressor_anguli_oris", 0.6),
                    ("frontalis_inner", 1.0),
                    ("frontalis_major", 0.6),
                    ("frontalis_outer", 0.5),
                    ("corrugator", 0.5),
                ],
                sphincter: 0.0,
                jaw_deg: 5.0,
            },
            // AU1 + AU2 + AU5 + AU26: brows raised, jaw dropped.
            Expression::Surprise => Activation {
                muscles: &[
                    ("frontalis_inner", 0.9),
                    ("frontalis_major", 1.0),
                    ("frontalis_outer", 0.9),
                ],
                sphincter: 0.0,
                jaw_deg: 12.0,
            },
            // AU9 + AU10 + AU15: nose wrinkler, upper-lip raiser, lip-corner depressor.
            Expression::Disgust => Activation {
                muscles: &[
                    ("depressor_anguli_oris", 0.3),
                    ("levator_labii_superioris", 0.7),
                    ("levator_labii_alaeque_nasi", 0.3),
                    ("corrugator", 0.4),
                ],
                sphincter: 0.0,
                jaw_deg: 0.0,
            },
        }
    }
}

impl Rig {
    /// The displacement of `activation` at each of `positions` (the neutral positions the
    /// rig was built on): the sum of every muscle's field, so the order of the muscles
    /// does not matter and zero activation is exactly zero.
    pub fn field(&self, positions: &[Point3<f64>], activation: &Activation) -> Vec<Vector3<f64>> {
        let mut out = vec![Vector3::zeros(); positions.len()];
        for &(name, k) in activation.muscles {
            for side in ["l", "r"] {
                if let Some(m) = self.muscle(&format!("{name}_{side}")) {
                    m.add_field(positions, &self.mobility, k, &mut out);
                }
            }
        }
        self.sphincter
            .add_field(positions, &self.mobility, activation.sphincter, &mut out);
        self.jaw.add_field(positions, activation.jaw_deg, &mut out);
        out
    }
}

/// Deltas shorter than this (metres) are written as zero: a hundredth of a millimetre is
/// invisible, and zeros make a target's glTF accessor sparse.
pub const MIN_DELTA: f32 = 1e-5;

/// What [`morph_targets`] adds to a head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExpressionOptions {
    /// The six muscle-driven expressions.
    pub muscles: bool,
    /// The template's blendshapes, carried onto the head.
    pub blendshapes: bool,
    pub names: ShapeNames,
}

impl Default for ExpressionOptions {
    fn default() -> Self {
        ExpressionOptions {
            muscles: true,
            blendshapes: true,
            names: ShapeNames::Template,
        }
    }
}

/// Why expressions cannot be added to a head.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExpressionError {
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error("morph target {0:?} is both a muscle expression and a blendshape")]
    DuplicateName(String),
}

/// The morph targets of a head with `positions` (one per template position: the
/// template's own or a fitted head's): the six expressions first, in [`Expression::ALL`]
/// order, then the carried `shapes`. Deltas are in metres, one per position.
pub fn morph_targets(
    template: &Template,
    weights: &RegionWeights,
    shapes: Option<&ShapeSet<'_>>,
    positions: &[Point3<f64>],
    options: &ExpressionOptions,
) -> Result<Vec<MorphTarget>, ExpressionError> {
    // The muscle rig and the transfer are independent: each fills the cores the other's
    // serial set-up leaves idle.
    let muscles = || -> Result<Vec<MorphTarget>, ExpressionError> {
        if !options.muscles {
            return Ok(Vec::new());
        }
        let rig = Rig::build(template, weights, positions)?;
        Ok(Expression::ALL
            .par_iter()
            .map(|&e| MorphTarget {
                name: e.name().to_string(),
                deltas: rig
                    .field(positions, &e.activation())
                    .iter()
                    .map(|d| d.cast::<f32>())
                    .collect(),
            })
            .collect())
    };
    let blendshapes = || -> Result<Vec<MorphTarget>, ExpressionError> {
        let (true, Some(set)) = (options.blendshapes, shapes) else {
            return Ok(Vec::new());
        };
        if positions.len() != template.mesh.positions.len() {
            return Err(RigError::PositionCount {
                positions: positions.len(),
                expected: template.mesh.positions.len(),
            }
            .into());
        }
        let transforms = LocalTransforms::between(&template.mesh, positions);
        Ok(transfer_shapes(set, &transforms, options.names))
    };
    let (muscles, blendshapes) = rayon::join(muscles, blendshapes);
    let mut targets = muscles?;
    for t in blendshapes? {
        if targets.iter().any(|e| e.name == t.name) {
            return Err(ExpressionError::DuplicateName(t.name));
        }
        targets.push(t);
    }
    targets.par_iter_mut().for_each(|target| {
        for d in &mut target.deltas {
            if d.norm_squared() < MIN_DELTA * MIN_DELTA {
                *d = Vector3::zeros();
            }
        }
    });
    Ok(targets)
}

/// A clip that cycles the six expressions (the first six of `mesh`'s morph targets, as
/// [`morph_targets`] orders them): each rises from neutral to full over half a second,
/// holds half a second and falls back, one after the other.
pub fn expression_cycle(mesh: &Mesh) -> MorphAnimation {
    let targets = mesh.morph_targets.len();
    let (mut times, mut weights) = (vec![0.0f32], vec![0.0f32; targets]);
    for e in 0..Expression::ALL.len().min(targets) {
        for w in [1.0f32, 1.0, 0.0] {
            times.push(times[times.len() - 1] + 0.5);
            let mut frame = vec![0.0f32; targets];
            frame[e] = w;
            weights.extend(frame);
        }
    }
    MorphAnimation {
        name: "expressions".into(),
        times,
        weights,
    }
}

/// Whether `mesh`'s first morph targets are the six expressions, in order.
pub fn has_expressions(mesh: &Mesh) -> bool {
    mesh.morph_targets.len() >= Expression::ALL.len()
        && Expression::ALL
            .iter()
            .zip(&mesh.morph_targets)
            .all(|(e, t)| e.name() == t.name)
}
