//! Radial kernels φ(r) for the interpolants (SPEC §2 and §3.2).
//!
//! Every parameter (Wendland support δ, exponential scale c) is a length in the caller's
//! units; `r` is a distance in the same units.

/// A radial kernel φ(r), r ≥ 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kernel {
    /// Wendland φ_{3,1}(r/δ) = (1 − t)_+^4 (4t + 1), t = r/δ: C², strictly positive
    /// definite on R³, zero for r ≥ δ.
    Wendland31 { support: f64 },
    /// Wendland φ_{3,2}(r/δ) = (1 − t)_+^6 (35t² + 18t + 3), t = r/δ: C⁴, strictly
    /// positive definite on R³, zero for r ≥ δ.
    Wendland32 { support: f64 },
    /// e^{−r/c} (Pighin 1998 with c = 64 mesh units): strictly positive definite on R³.
    Exponential { scale: f64 },
    /// φ(r) = r, the 3-D biharmonic spline: conditionally positive definite of order 1.
    Biharmonic,
    /// φ(r) = r³, the 3-D triharmonic spline: conditionally positive definite of order 2,
    /// so it needs the affine term for a guaranteed solvable system.
    Triharmonic,
}

impl Kernel {
    /// φ(r).
    pub fn eval(&self, r: f64) -> f64 {
        match *self {
            Kernel::Wendland31 { support } => wendland31(r / support),
            Kernel::Wendland32 { support } => wendland32(r / support),
            Kernel::Exponential { scale } => (-r / scale).exp(),
            Kernel::Biharmonic => r,
            Kernel::Triharmonic => r * r * r,
        }
    }

    /// Whether φ vanishes beyond a finite radius (the Wendland kernels).
    pub fn is_compact(&self) -> bool {
        self.support().is_some()
    }

    /// The support radius δ of a compact kernel; `None` for global kernels.
    pub fn support(&self) -> Option<f64> {
        match *self {
            Kernel::Wendland31 { support } | Kernel::Wendland32 { support } => Some(support),
            _ => None,
        }
    }

    /// Whether the kernel is strictly positive definite on R³, so that Φ alone (no
    /// polynomial term) is SPD for distinct centres.
    pub fn is_positive_definite(&self) -> bool {
        !matches!(self, Kernel::Biharmonic | Kernel::Triharmonic)
    }

    /// The same kernel after distances are multiplied by `factor` (> 0): length
    /// parameters scale with it. The polyharmonic kernels are scale-free (φ(sr) is a
    /// multiple of φ(r)), so they are unchanged; that only rescales the coefficients.
    pub(crate) fn rescaled(self, factor: f64) -> Kernel {
        match self {
            Kernel::Wendland31 { support } => Kernel::Wendland31 {
                support: support * factor,
            },
            Kernel::Wendland32 { support } => Kernel::Wendland32 {
                support: support * factor,
            },
            Kernel::Exponential { scale } => Kernel::Exponential {
                scale: scale * factor,
            },
            k => k,
        }
    }

    /// Whether the length parameter is finite and positive.
    pub(crate) fn is_valid(&self) -> bool {
        match *self {
            Kernel::Wendland31 { support } | Kernel::Wendland32 { support } => {
                support.is_finite() && support > 0.0
            }
            Kernel::Exponential { scale } => scale.is_finite() && scale > 0.0,
            Kernel::Biharmonic | Kernel::Triharmonic => true,
        }
    }
}

/// Which Wendland function the multilevel interpolant uses on every level (SPEC §3.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WendlandKind {
    /// φ_{3,1}: C², the default.
    #[default]
    Phi31,
    /// φ_{3,2}: C⁴, smoother but a little wider in effect.
    Phi32,
}

impl WendlandKind {
    /// The kernel with support radius `support` (caller units).
    pub fn with_support(self, support: f64) -> Kernel {
        match self {
            WendlandKind::Phi31 => Kernel::Wendland31 { support },
            WendlandKind::Phi32 => Kernel::Wendland32 { support },
        }
    }
}

/// φ_{3,1}(t) = (1 − t)_+^4 (4t + 1), t ≥ 0.
#[inline]
pub(crate) fn wendland31(t: f64) -> f64 {
    wendland31_clamped(t.min(1.0))
}

/// φ_{3,1}(t) for t ∈ [0, 1] (no branch; exactly 0 at t = 1).
#[inline(always)]
pub(crate) fn wendland31_clamped(t: f64) -> f64 {
    let u = 1.0 - t;
    let u2 = u * u;
    u2 * u2 * (4.0 * t + 1.0)
}

/// φ_{3,2}(t) = (1 − t)_+^6 (35t² + 18t + 3), t ≥ 0.
#[inline]
pub(crate) fn wendland32(t: f64) -> f64 {
    wendland32_clamped(t.min(1.0))
}

/// φ_{3,2}(t) for t ∈ [0, 1] (no branch; exactly 0 at t = 1).
#[inline(always)]
pub(crate) fn wendland32_clamped(t: f64) -> f64 {
    let u = 1.0 - t;
    let u3 = u * u * u;
    u3 * u3 * ((35.0 * t + 18.0) * t + 3.0)
}
