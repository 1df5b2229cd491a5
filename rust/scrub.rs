//! The diagonal Fisher kernels: validate, accumulate, and scrub in place.
//!
//! Scrubbing adds `min(c · (F_i + damping)^power, max_std) · e_i` to each weight, with
//! `c = (lam · sigma²)^(1/4)` and `e ~ N(0, I)` from [`crate::rng`]. Every function checks all
//! of its input before it writes anything, so an error leaves every buffer as it was.

use crate::chunks::{sum_over_chunks, Par};
use crate::error::KernelError;
use crate::rng::{chunk_key, fill_normal, CHUNK};

/// The scalar arguments of a scrub, as the user gave them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScrubOptions {
    /// Forgetting strength λ ≥ 0; 0 leaves the weights bit-for-bit unchanged.
    pub lam: f64,
    /// Uncertainty σ ≥ 0 of the quadratic approximation; enters as (λσ²)^(1/4).
    pub sigma: f64,
    /// Added to every Fisher entry before the power, ≥ 0.
    pub damping: f64,
    /// Exponent on the damped Fisher, in [-1, 0]: -1/4 is the thesis's F^(-1/4).
    pub power: f64,
    /// Cap on the per-weight noise std, > 0; `None` for no cap.
    pub max_std: Option<f64>,
}

impl ScrubOptions {
    /// The thesis's defaults (σ = 1, damping 1e-8, power −1/4, no cap) at strength `lam`.
    #[must_use]
    pub fn new(lam: f64) -> Self {
        Self {
            lam,
            sigma: 1.0,
            damping: 1e-8,
            power: -0.25,
            max_std: None,
        }
    }

    /// Checks every scalar and returns the per-element noise rule.
    ///
    /// # Errors
    /// [`KernelError::InvalidScalar`] naming the first argument out of its domain, or `damping`
    /// when no `max_std` is given and a zero Fisher entry would get a noise std that is not a
    /// finite f32.
    pub fn noise_scale(&self) -> Result<NoiseScale, KernelError> {
        let nonneg = "finite and >= 0";
        require(
            "lam",
            self.lam,
            self.lam.is_finite() && self.lam >= 0.0,
            nonneg,
        )?;
        require(
            "sigma",
            self.sigma,
            self.sigma.is_finite() && self.sigma >= 0.0,
            nonneg,
        )?;
        let damping_ok = self.damping.is_finite() && self.damping >= 0.0;
        require("damping", self.damping, damping_ok, nonneg)?;
        let power_ok = (-1.0..=0.0).contains(&self.power);
        require("power", self.power, power_ok, "in [-1, 0]")?;
        if let Some(m) = self.max_std {
            require("max_std", m, m > 0.0 && !m.is_nan(), "> 0 (or None)")?;
        }
        let c = (self.lam * self.sigma * self.sigma).powf(0.25);
        let max_std = self
            .max_std
            .map_or(f32::INFINITY, |m| m.min(f64::from(f32::MAX)) as f32);
        if self.max_std.is_none() && c > 0.0 {
            // The largest std is the one at F = 0; it must be a finite f32 when nothing caps it.
            let damped = f64::from(self.damping as f32).powf(self.power);
            let finite = damped < f64::from(f32::MAX) && c * damped < f64::from(f32::MAX);
            let why = "large enough that the noise std at a zero Fisher entry is finite \
                       (or give max_std)";
            require("damping", self.damping, finite, why)?;
        }
        let power = match self.power {
            -0.25 => Power::InvFourthRoot,
            -0.5 => Power::InvSqrt,
            p => Power::Other(p as f32),
        };
        Ok(NoiseScale {
            c: c as f32,
            damping: self.damping as f32,
            power,
            max_std,
        })
    }
}

fn require(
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

/// The validated per-element noise rule: `std(F) = min(c · (F + damping)^power, max_std)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseScale {
    c: f32,
    damping: f32,
    power: Power,
    max_std: f32,
}

impl NoiseScale {
    /// True when the scrub adds nothing (λ = 0 or σ = 0).
    #[must_use]
    pub fn is_zero(&self) -> bool {
        self.c == 0.0
    }

    /// `params[i] += std(fisher[i]) · noise[i]` (noise as f32 bits, see [`fill_normal`]), with
    /// the power's branch hoisted out of the loop. The roots are the hardware's: correctly
    /// rounded, so the same bits everywhere, and exact at the edges (`c/0 = ∞`, capped).
    #[inline(always)]
    fn add_noise(&self, params: &mut [f32], fisher: &[f32], noise: &[u32]) {
        let c = self.c;
        match self.power {
            Power::InvFourthRoot => self.add_with(params, fisher, noise, |x| c / x.sqrt().sqrt()),
            Power::InvSqrt => self.add_with(params, fisher, noise, |x| c / x.sqrt()),
            Power::Other(p) => self.add_with(params, fisher, noise, |x| c * x.powf(p)),
        }
    }

    /// The loop itself; `scaled(x)` is `c · x^power`.
    #[inline(always)]
    fn add_with(
        &self,
        params: &mut [f32],
        fisher: &[f32],
        noise: &[u32],
        scaled: impl Fn(f32) -> f32,
    ) {
        for ((w, &f), &e) in params.iter_mut().zip(fisher).zip(noise) {
            let s = scaled(f + self.damping);
            let s = if s < self.max_std { s } else { self.max_std };
            *w = s.mul_add(f32::from_bits(e), *w);
        }
    }
}

/// How a batch of squared gradients is folded into the running Fisher.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Average {
    /// Running mean over every batch since the last reset.
    Mean,
    /// Exponential moving average `F ← decay · F + (1 − decay) · g`.
    Ema { decay: f64 },
}

impl Average {
    /// Weight of the new batch when `count` batches are already in. The first batch always
    /// replaces the buffer, so an EMA starts unbiased.
    ///
    /// # Errors
    /// [`KernelError::InvalidScalar`] for an EMA `decay` outside [0, 1).
    pub fn batch_weight(self, count: u64) -> Result<f32, KernelError> {
        if let Self::Ema { decay } = self {
            require(
                "decay",
                decay,
                (0.0..1.0).contains(&decay),
                "in [0, 1) (or None)",
            )?;
        }
        Ok(match (self, count) {
            (_, 0) => 1.0,
            (Self::Mean, n) => (1.0 / (n as f64 + 1.0)) as f32,
            (Self::Ema { decay }, _) => (1.0 - decay) as f32,
        })
    }
}

/// Checks that every entry is finite and non-negative; `name` is the argument's name.
///
/// # Errors
/// [`KernelError::InvalidEntry`] with the first bad entry.
pub fn check_entries(name: &'static str, x: &[f32], par: Par<'_>) -> Result<(), KernelError> {
    let valid = |v: f32| (0.0..=f32::MAX).contains(&v);
    // A branch-free pass the compiler vectorises; the slow search runs only on failure.
    let bad = sum_over_chunks(x, par, |_, chunk| {
        f64::from(u8::from(!chunk.iter().fold(true, |ok, &v| ok & valid(v))))
    });
    if bad == 0.0 {
        return Ok(());
    }
    let index = x.iter().position(|&v| !valid(v)).unwrap_or_default();
    Err(KernelError::InvalidEntry {
        name,
        index,
        value: x[index],
    })
}

/// Checks the entries of a Fisher buffer ([`check_entries`]) and returns their sum in f64.
///
/// # Errors
/// [`KernelError::InvalidEntry`] with the first bad entry.
pub fn fisher_trace(name: &'static str, fisher: &[f32], par: Par<'_>) -> Result<f64, KernelError> {
    check_entries(name, fisher, par)?;
    Ok(sum_over_chunks(fisher, par, |_, chunk| lane_sum(chunk)))
}

/// Sum in f64 over eight interleaved accumulators, added in a fixed order: the same bits every
/// time, and unlike one running sum it is not bound by the latency of each addition.
#[inline(always)]
fn lane_sum(x: &[f32]) -> f64 {
    const WIDTH: usize = 8;
    let mut acc = [0f64; WIDTH];
    let blocks = x.chunks_exact(WIDTH);
    let tail: f64 = blocks.remainder().iter().map(|&v| f64::from(v)).sum();
    for block in blocks {
        for (a, &v) in acc.iter_mut().zip(block) {
            *a += f64::from(v);
        }
    }
    acc.iter().sum::<f64>() + tail
}

fn same_length(
    name: &'static str,
    len: usize,
    other: &'static str,
    other_len: usize,
) -> Result<(), KernelError> {
    if len == other_len {
        Ok(())
    } else {
        Err(KernelError::LengthMismatch {
            name,
            len,
            other,
            other_len,
        })
    }
}

/// Adds Fisher-shaped noise to `params` in place and returns Tr(F) = Σ `grads_sq` (f64).
///
/// The noise is the stream `seed`; see [`crate::rng`].
///
/// # Errors
/// A length mismatch, a scalar out of its domain, or a bad `grads_sq` entry; `params` is then
/// untouched.
pub fn scrub(
    params: &mut [f32],
    grads_sq: &[f32],
    opts: &ScrubOptions,
    seed: u64,
    par: Par<'_>,
) -> Result<f64, KernelError> {
    same_length("grads_sq", grads_sq.len(), "params", params.len())?;
    let scale = opts.noise_scale()?;
    if scale.is_zero() {
        return fisher_trace("grads_sq", grads_sq, par);
    }
    check_entries("grads_sq", grads_sq, par)?;
    // The trace is summed in the same pass, while each chunk of the Fisher is in cache.
    Ok(sum_over_chunks((params, grads_sq), par, |k, (w, f)| {
        simd::scrub_chunk(w, f, &scale, chunk_key(seed, k as u64));
        lane_sum(f)
    }))
}

/// Folds `grads_sq` into `fisher` (weight from [`Average::batch_weight`]) and returns the new
/// Tr(F) in f64.
///
/// # Errors
/// A length mismatch, a bad `decay`, or a bad `grads_sq` entry; `fisher` is then untouched.
pub fn accumulate(
    fisher: &mut [f32],
    grads_sq: &[f32],
    average: Average,
    count: u64,
    par: Par<'_>,
) -> Result<f64, KernelError> {
    same_length("grads_sq", grads_sq.len(), "fisher", fisher.len())?;
    let w = average.batch_weight(count)?;
    check_entries("grads_sq", grads_sq, par)?;
    Ok(sum_over_chunks((fisher, grads_sq), par, |_, (f, g)| {
        simd::accumulate_chunk(f, g, w)
    }))
}

/// [`accumulate`] then [`scrub`] from the updated Fisher, in one pass over the buffers.
///
/// # Errors
/// Any error of either; `params` and `fisher` are then untouched.
pub fn accumulate_scrub(
    params: &mut [f32],
    fisher: &mut [f32],
    grads_sq: &[f32],
    (average, count): (Average, u64),
    opts: &ScrubOptions,
    seed: u64,
    par: Par<'_>,
) -> Result<f64, KernelError> {
    same_length("fisher", fisher.len(), "params", params.len())?;
    same_length("grads_sq", grads_sq.len(), "params", params.len())?;
    let w = average.batch_weight(count)?;
    let scale = opts.noise_scale()?;
    check_entries("grads_sq", grads_sq, par)?;
    Ok(sum_over_chunks(
        (params, fisher, grads_sq),
        par,
        |k, (p, f, g)| {
            let trace = simd::accumulate_chunk(f, g, w);
            if !scale.is_zero() {
                simd::scrub_chunk(p, f, &scale, chunk_key(seed, k as u64));
            }
            trace
        },
    ))
}

/// The chunk kernels, compiled twice: for the baseline target and with AVX2 and FMA, picked at
/// run time. Both give the same bits (see [`crate::fastmath`]).
mod simd {
    use super::{fill_normal, lane_sum, NoiseScale, CHUNK};

    #[inline(always)]
    fn scrub_chunk_body(params: &mut [f32], fisher: &[f32], scale: &NoiseScale, key: u64) {
        // A short last chunk uses the first elements of a full one, so element i's noise
        // depends only on (seed, i).
        let mut noise = [0u32; CHUNK];
        fill_normal(key, &mut noise);
        scale.add_noise(params, fisher, &noise[..params.len()]);
    }

    #[inline(always)]
    fn accumulate_chunk_body(fisher: &mut [f32], grads_sq: &[f32], w: f32) -> f64 {
        let keep = 1.0 - w;
        for (f, &g) in fisher.iter_mut().zip(grads_sq) {
            *f = keep.mul_add(*f, w * g);
        }
        lane_sum(fisher)
    }

    /// Defines `$name`, which runs `$body` through its AVX2+FMA build when the CPU has both.
    macro_rules! dispatch {
        ($name:ident, $avx2:ident, $body:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn $avx2($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }

            pub(super) fn $name($($arg: $ty),*) -> $ret {
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU was just checked to support AVX2 and FMA.
                    return unsafe { $avx2($($arg),*) };
                }
                $body($($arg),*)
            }
        };
    }

    dispatch!(scrub_chunk, scrub_chunk_avx2, scrub_chunk_body,
        (params: &mut [f32], fisher: &[f32], scale: &NoiseScale, key: u64) -> ());
    dispatch!(accumulate_chunk, accumulate_chunk_avx2, accumulate_chunk_body,
        (fisher: &mut [f32], grads_sq: &[f32], w: f32) -> f64);
}
