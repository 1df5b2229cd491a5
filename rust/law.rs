//! The noise law: how a weight's diagonal Fisher entry sets the std of its noise.
//!
//! Two laws, both `std_i = min(c · x_i^power, max_std)` with `c = (λσ²)^(1/4)`:
//!
//! - [`Law::Absolute`], the thesis's formula: `x_i = F_i + damping`.
//! - [`Law::Relative`]: per segment `s` of the buffer (a layer's weight or bias),
//!   `x_i = samples · max(F_i / F̄_s, floor)`, with `F̄_s` the segment's mean Fisher. The Fisher
//!   only shapes the noise, so λ sets its strength whatever the task's Fisher magnitude, and
//!   the floor bounds the largest std at `floor^power` times that of a weight of mean Fisher.
//!
//! Validation is in two steps: [`ScrubOptions::noise_scale`] checks the scalars,
//! [`NoiseScale::plan`] turns them and each segment's sum and minimum into per-segment
//! constants, refusing a law that would give some entry a non-finite std.

use crate::error::KernelError;

/// Where the noise std of a weight comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Law {
    /// `x = F + damping`: the thesis's `(λσ²)^(1/4) (F + damping)^power`.
    Absolute,
    /// `x = samples · max(F / F̄_segment, floor)`: the Fisher relative to its segment's mean.
    Relative {
        /// Lower bound on `F / F̄`, >= 0: zero-Fisher weights get `c (samples · floor)^power`.
        floor: f64,
        /// The mean Fisher is taken as that of this many samples, > 0: it sets the std of a
        /// weight of mean Fisher, `c · samples^power`.
        samples: f64,
    },
}

/// The scalar arguments of a scrub, as the user gave them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScrubOptions {
    /// Forgetting strength λ ≥ 0; 0 leaves the weights bit-for-bit unchanged.
    pub lam: f64,
    /// Uncertainty σ ≥ 0 of the quadratic approximation; enters as (λσ²)^(1/4).
    pub sigma: f64,
    /// Added to every Fisher entry before the power (absolute law), ≥ 0.
    pub damping: f64,
    /// Exponent on the damped Fisher, in [-1, 0]: -1/4 is the thesis's F^(-1/4).
    pub power: f64,
    /// Cap on the per-weight noise std, > 0; `None` for no cap.
    pub max_std: Option<f64>,
    /// How the Fisher enters.
    pub law: Law,
}

impl ScrubOptions {
    /// The thesis's defaults (σ = 1, damping 1e-8, power −1/4, no cap, absolute law) at `lam`.
    #[must_use]
    pub fn new(lam: f64) -> Self {
        Self {
            lam,
            sigma: 1.0,
            damping: 1e-8,
            power: -0.25,
            max_std: None,
            law: Law::Absolute,
        }
    }

    /// Checks every scalar and returns the validated rule.
    ///
    /// # Errors
    /// [`KernelError::InvalidScalar`] naming the first argument out of its domain.
    pub fn noise_scale(&self) -> Result<NoiseScale, KernelError> {
        let nonneg = "finite and >= 0";
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        require("lam", self.lam, finite_nonneg(self.lam), nonneg)?;
        require("sigma", self.sigma, finite_nonneg(self.sigma), nonneg)?;
        require("damping", self.damping, finite_nonneg(self.damping), nonneg)?;
        let power_ok = (-1.0..=0.0).contains(&self.power);
        require("power", self.power, power_ok, "in [-1, 0]")?;
        if let Some(m) = self.max_std {
            require("max_std", m, m > 0.0 && !m.is_nan(), "> 0 (or None)")?;
        }
        let law = match self.law {
            Law::Absolute => Law32::Absolute {
                damping: self.damping as f32,
            },
            Law::Relative { floor, samples } => {
                require("floor", floor, finite_nonneg(floor), nonneg)?;
                let samples_ok = samples.is_finite() && samples > 0.0 && samples <= 1e30;
                require("samples", samples, samples_ok, "finite, > 0 and <= 1e30")?;
                Law32::Relative {
                    floor: floor as f32,
                    samples,
                }
            }
        };
        let power = match self.power {
            -0.25 => Power::InvFourthRoot,
            -0.5 => Power::InvSqrt,
            p => Power::Other(p as f32),
        };
        Ok(NoiseScale {
            c: (self.lam * self.sigma * self.sigma).powf(0.25) as f32,
            power,
            max_std: self
                .max_std
                .map_or(f32::INFINITY, |m| m.min(f64::from(f32::MAX)) as f32),
            law,
        })
    }
}

pub(crate) fn require(
    name: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), KernelError> {
    if ok {
        Ok(())
    } else {
        Err(KernelError::InvalidScalar {
            name,
            value,
            expected,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Power {
    InvFourthRoot,
    InvSqrt,
    Other(f32),
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Law32 {
    Absolute { damping: f32 },
    Relative { floor: f32, samples: f64 },
}

/// The validated scalars of a scrub.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseScale {
    c: f32,
    power: Power,
    max_std: f32,
    law: Law32,
}

/// The sum (f64) and smallest entry of one segment of a Fisher buffer.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Summary {
    pub sum: f64,
    pub min: f32,
    pub len: usize,
}

/// One segment's rule: `x = max(F · a + b, lo)`, `std = min(c · x^power, max_std)`, and
/// `bound`, the largest std it can give (the one at F = 0: the cap or the floor).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// One past the segment's last element, in the whole buffer.
    pub end: usize,
    a: f32,
    b: f32,
    lo: f32,
    pub bound: f32,
}

impl NoiseScale {
    /// True when the scrub adds nothing (λ = 0 or σ = 0).
    #[must_use]
    pub fn is_zero(&self) -> bool {
        self.c == 0.0
    }

    /// The per-segment rules for a buffer whose consecutive segments have these summaries.
    ///
    /// # Errors
    /// [`KernelError::InvalidScalar`] naming `damping` (absolute law) or `floor` (relative)
    /// when nothing caps the noise and an entry would get a std that is not a finite f32.
    pub fn plan(&self, segments: &[Summary]) -> Result<Vec<Segment>, KernelError> {
        let mut end = 0;
        let mut plan = Vec::with_capacity(segments.len());
        for s in segments {
            end += s.len;
            let (a, b, lo) = match self.law {
                Law32::Absolute { damping } => (1.0, damping, 0.0),
                Law32::Relative { floor, samples } => {
                    let mean = s.sum / s.len.max(1) as f64;
                    // An all-zero segment carries no information: every weight at the floor.
                    let a = if mean > 0.0 { samples / mean } else { 0.0 };
                    let lo = samples * f64::from(floor);
                    (a.min(f64::from(f32::MAX)) as f32, 0.0, lo as f32)
                }
            };
            let seg = Segment {
                end,
                a,
                b,
                lo,
                bound: self.std(Self::x(0.0, a, b, lo)),
            };
            if s.len > 0 && !self.is_zero() && self.max_std.is_infinite() {
                let largest = self.std(Self::x(s.min, a, b, lo));
                let (name, value) = match self.law {
                    Law32::Absolute { damping } => ("damping", f64::from(damping)),
                    Law32::Relative { floor, .. } => ("floor", f64::from(floor)),
                };
                let why = "large enough that the noise std of the smallest Fisher entry is \
                           finite (or give max_std)";
                require(name, value, largest.is_finite(), why)?;
            }
            plan.push(seg);
        }
        Ok(plan)
    }

    #[inline(always)]
    fn x(f: f32, a: f32, b: f32, lo: f32) -> f32 {
        // For the absolute law a = 1 and lo = 0, so this is exactly F + damping.
        f.mul_add(a, b).max(lo)
    }

    /// `min(c · x^power, max_std)`. The roots are the hardware's: correctly rounded, so the
    /// same bits everywhere, and exact at the edges (`c/0 = ∞`, then capped).
    #[inline(always)]
    fn std(&self, x: f32) -> f32 {
        let s = match self.power {
            Power::InvFourthRoot => self.c / x.sqrt().sqrt(),
            Power::InvSqrt => self.c / x.sqrt(),
            Power::Other(p) => self.c * x.powf(p),
        };
        if s < self.max_std {
            s
        } else {
            self.max_std
        }
    }

    /// `params[i] += std(fisher[i]) · noise[i]` over one segment's piece (noise as f32 bits,
    /// see [`crate::rng::fill_normal`]), with the power's branch hoisted out of the loop.
    #[inline(always)]
    pub fn add_noise(&self, seg: &Segment, params: &mut [f32], fisher: &[f32], noise: &[u32]) {
        let c = self.c;
        // The same expressions as in `std`, so both give the same bits.
        match self.power {
            Power::InvFourthRoot => {
                self.add_with(seg, params, fisher, noise, |x| c / x.sqrt().sqrt());
            }
            Power::InvSqrt => self.add_with(seg, params, fisher, noise, |x| c / x.sqrt()),
            Power::Other(p) => self.add_with(seg, params, fisher, noise, |x| c * x.powf(p)),
        }
    }

    /// The loop itself; `scaled(x)` is `c · x^power`.
    #[inline(always)]
    fn add_with(
        &self,
        seg: &Segment,
        params: &mut [f32],
        fisher: &[f32],
        noise: &[u32],
        scaled: impl Fn(f32) -> f32,
    ) {
        let (a, b, lo, cap) = (seg.a, seg.b, seg.lo, self.max_std);
        for ((w, &f), &e) in params.iter_mut().zip(fisher).zip(noise) {
            let s = scaled(f.mul_add(a, b).max(lo));
            let s = if s < cap { s } else { cap };
            *w = s.mul_add(f32::from_bits(e), *w);
        }
    }

    /// The std of every element of one segment's piece, for the statistics pass.
    #[inline(always)]
    pub fn stds(&self, seg: &Segment, fisher: &[f32], out: &mut [f32]) {
        for (s, &f) in out.iter_mut().zip(fisher) {
            *s = self.std(Self::x(f, seg.a, seg.b, seg.lo));
        }
    }
}

/// The pieces `(segment, lo, hi)` (chunk-local `[lo, hi)`) of a chunk of `len` elements that
/// starts at `start` in the whole buffer, in order. An iterator, not a callback, so the loop
/// over each piece stays in the caller: compiled with its instruction set (a closure is a
/// function of its own, and LLVM may leave it outside the AVX2+FMA build).
pub struct Pieces<'a> {
    plan: &'a [Segment],
    next: usize,
    start: usize,
    lo: usize,
    len: usize,
}

#[inline(always)]
pub fn pieces(plan: &[Segment], start: usize, len: usize) -> Pieces<'_> {
    let next = plan.partition_point(|s| s.end <= start);
    Pieces {
        plan,
        next,
        start,
        lo: 0,
        len,
    }
}

impl<'a> Iterator for Pieces<'a> {
    type Item = (&'a Segment, usize, usize);

    #[inline(always)]
    fn next(&mut self) -> Option<Self::Item> {
        if self.lo >= self.len {
            return None;
        }
        let seg = &self.plan[self.next];
        let (lo, hi) = (self.lo, (seg.end - self.start).min(self.len));
        self.next += 1;
        self.lo = hi;
        Some((seg, lo, hi))
    }
}
