//! The diagonal Fisher kernels: validate, accumulate, and scrub in place.
//!
//! Scrubbing adds `std_i · e_i` to each weight, with `std_i` from the noise law of
//! [`crate::law`] and `e ~ N(0, I)` from [`crate::rng`]. Every function checks all of its input
//! before it writes anything, so an error leaves every buffer as it was. On request a scrub also
//! returns [`ScrubStats`] of the stds it used, computed in the same pass.

use crate::chunks::{map_chunks, sum_over_chunks, Par};
use crate::error::KernelError;
use crate::law::{pieces, require, NoiseScale, ScrubOptions, Segment, Summary};
use crate::rng::{chunk_key, CHUNK};
use std::sync::{Mutex, PoisonError};

/// Bins of the histogram of noise stds: a std's f32 bits shifted right by [`HIST_SHIFT`], so 16
/// bins per octave (each 4.4% wide) over the whole positive f32 range.
pub const HIST_BINS: usize = 1 << 12;
/// See [`HIST_BINS`]: bin `b` holds the stds in `[f32::from_bits(b << 19), f32::from_bits((b + 1) << 19))`.
pub const HIST_SHIFT: u32 = 19;

/// What one scrub did, per weight, summed over the buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct ScrubStats {
    /// Weights whose std is the largest its segment allows (the cap, or the floor's std).
    pub capped: u64,
    /// Σ std² in f64: the expected squared norm of the noise.
    pub energy: f64,
    /// Counts of the stds per bin (see [`HIST_BINS`]).
    pub histogram: Vec<u64>,
}

/// The result of a scrub: Tr(F) = Σ F (f64) and, when asked for, its statistics.
#[derive(Clone, Debug, PartialEq)]
pub struct Scrubbed {
    pub trace: f64,
    pub stats: Option<ScrubStats>,
}

/// Everything about a scrub but the buffers.
#[derive(Clone, Copy, Debug)]
pub struct Request<'a> {
    pub opts: ScrubOptions,
    /// One past the last element of each consecutive segment (e.g. each layer's weight and
    /// bias), the last one the buffer's length; empty for one segment. Only the relative law
    /// reads them, but they are checked for either.
    pub segments: &'a [usize],
    /// The noise stream; see [`crate::rng`].
    pub seed: u64,
    /// Whether to compute [`ScrubStats`].
    pub stats: bool,
}

impl Request<'_> {
    /// One segment, no statistics.
    #[must_use]
    pub fn new(opts: ScrubOptions, seed: u64) -> Self {
        Self {
            opts,
            segments: &[],
            seed,
            stats: false,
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

/// Checks `segments` against a buffer of `len` elements and returns each segment's length.
fn segment_lengths(segments: &[usize], len: usize) -> Result<Vec<usize>, KernelError> {
    if segments.is_empty() {
        return Ok(vec![len]);
    }
    let bad = |reason: String| Err(KernelError::InvalidSegments { reason });
    let mut start = 0;
    let mut lengths = Vec::with_capacity(segments.len());
    for (i, &end) in segments.iter().enumerate() {
        if end < start {
            return bad(format!(
                "must not decrease, but entry {i} is {end} after {start}"
            ));
        }
        lengths.push(end - start);
        start = end;
    }
    if start != len {
        return bad(format!(
            "must end at the buffer's length {len}, got {start}"
        ));
    }
    Ok(lengths)
}

/// One chunk's part of a [`Summary`], and whether it saw a bad entry.
#[derive(Clone, Copy, Default)]
struct Part {
    sum: f64,
    min: f32,
    bad: bool,
}

/// The [`Summary`] of each segment of the Fisher that `part(range)` describes chunk by chunk
/// (a segment's chunks start at the segment, so the sums do not depend on the threads).
fn summarize(
    lengths: &[usize],
    par: Par<'_>,
    part: impl Fn(std::ops::Range<usize>) -> Part + Sync,
) -> (Vec<Summary>, bool) {
    let mut start = 0;
    let mut any_bad = false;
    let summaries = lengths
        .iter()
        .map(|&len| {
            let first = start;
            let parts = map_chunks(len, par, |k, n| {
                let lo = first + k * CHUNK;
                part(lo..lo + n)
            });
            start += len;
            any_bad |= parts.iter().any(|p| p.bad);
            Summary {
                sum: parts.iter().map(|p| p.sum).sum(),
                min: parts.iter().fold(f32::INFINITY, |m, p| m.min(p.min)),
                len,
            }
        })
        .collect();
    (summaries, any_bad)
}

/// Validates a Fisher buffer and summarises its segments.
fn summarize_fisher(
    name: &'static str,
    fisher: &[f32],
    lengths: &[usize],
    par: Par<'_>,
) -> Result<Vec<Summary>, KernelError> {
    let (summaries, bad) = summarize(lengths, par, |r| simd::part_of(&fisher[r]));
    if bad {
        check_entries(name, fisher, Par::Seq)?;
    }
    Ok(summaries)
}

/// Adds Fisher-shaped noise to `params` in place and returns Tr(F) = Σ `grads_sq` (f64), with
/// the options of `opts`, one segment and no statistics.
///
/// # Errors
/// See [`scrub_with`].
pub fn scrub(
    params: &mut [f32],
    grads_sq: &[f32],
    opts: &ScrubOptions,
    seed: u64,
    par: Par<'_>,
) -> Result<f64, KernelError> {
    scrub_with(Some(params), grads_sq, &Request::new(*opts, seed), par).map(|s| s.trace)
}

/// Adds Fisher-shaped noise to `params` in place (or, with `params = None`, only computes what
/// it would add) and returns Tr(F) = Σ `grads_sq` (f64) and the statistics asked for.
///
/// # Errors
/// A length mismatch, bad segments, a scalar out of its domain, a bad `grads_sq` entry, or a
/// law that would give some entry infinite noise; `params` is then untouched.
pub fn scrub_with(
    params: Option<&mut [f32]>,
    grads_sq: &[f32],
    req: &Request<'_>,
    par: Par<'_>,
) -> Result<Scrubbed, KernelError> {
    if let Some(p) = &params {
        same_length("grads_sq", grads_sq.len(), "params", p.len())?;
    }
    let checked = Checked::new(grads_sq, req, par)?;
    Ok(checked.apply(params, grads_sq, req, par))
}

/// [`scrub_with`] on `rows` equal rows of `params` and `grads_sq` (an ensemble's `[K, P]`
/// buffers), row k with `reqs[k]`: its own λ, law and noise stream, so row k gets exactly the
/// noise of [`scrub_with`] on it alone. Every row is checked before any is written.
///
/// # Errors
/// As [`scrub_with`], for the first bad row (its index in the message); then nothing is written.
pub fn scrub_rows(
    mut params: Option<&mut [f32]>,
    grads_sq: &[f32],
    reqs: &[Request<'_>],
    par: Par<'_>,
) -> Result<Vec<Scrubbed>, KernelError> {
    if let Some(p) = &params {
        same_length("grads_sq", grads_sq.len(), "params", p.len())?;
    }
    let rows = reqs.len().max(1);
    if grads_sq.len() % rows != 0 {
        return Err(KernelError::InvalidScalar {
            name: "rows",
            value: reqs.len() as f64,
            expected: "a divisor of the buffers' length",
        });
    }
    let width = grads_sq.len() / rows;
    let row = |k: usize| k * width..(k + 1) * width;
    let checked = reqs
        .iter()
        .enumerate()
        .map(|(k, req)| Checked::new(&grads_sq[row(k)], req, par).map_err(|e| e.in_row(k)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(checked
        .iter()
        .zip(reqs)
        .enumerate()
        .map(|(k, (c, req))| {
            let p = params.as_deref_mut().map(|p| &mut p[row(k)]);
            c.apply(p, &grads_sq[row(k)], req, par)
        })
        .collect())
}

/// Everything a scrub derives from its Fisher and options before it writes, all checked.
struct Checked {
    scale: NoiseScale,
    plan: Vec<Segment>,
    trace: f64,
}

impl Checked {
    fn new(grads_sq: &[f32], req: &Request<'_>, par: Par<'_>) -> Result<Self, KernelError> {
        let lengths = segment_lengths(req.segments, grads_sq.len())?;
        let scale = req.opts.noise_scale()?;
        let summaries = summarize_fisher("grads_sq", grads_sq, &lengths, par)?;
        let plan = scale.plan(&summaries)?;
        let trace = summaries.iter().map(|s| s.sum).sum();
        Ok(Self { scale, plan, trace })
    }

    fn apply(
        &self,
        params: Option<&mut [f32]>,
        grads_sq: &[f32],
        req: &Request<'_>,
        par: Par<'_>,
    ) -> Scrubbed {
        let (scale, plan, seed) = (&self.scale, &self.plan, req.seed);
        let stats = if scale.is_zero() {
            req.stats.then(|| zero_stats(grads_sq.len()))
        } else {
            match (params, req.stats) {
                (Some(p), false) => {
                    map_chunks((p, grads_sq), par, |k, (w, f)| {
                        simd::scrub_chunk(w, f, scale, plan, k * CHUNK, chunk_key(seed, k as u64));
                    });
                    None
                }
                (Some(p), true) => Some(with_stats(|hist| {
                    map_chunks((p, grads_sq), par, |k, (w, f)| {
                        let key = chunk_key(seed, k as u64);
                        hist.add(simd::stats_chunk(Some(w), f, scale, plan, k * CHUNK, key))
                    })
                })),
                (None, true) => Some(with_stats(|hist| {
                    map_chunks(grads_sq, par, |k, f| {
                        hist.add(simd::stats_chunk(None, f, scale, plan, k * CHUNK, 0))
                    })
                })),
                (None, false) => None,
            }
        };
        Scrubbed {
            trace: self.trace,
            stats,
        }
    }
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
        simd::accumulate_chunk(f, g, w);
        lane_sum(f)
    }))
}

/// [`accumulate`] then [`scrub`] from the updated Fisher, in one pass over the buffers, with
/// one segment and no statistics.
///
/// # Errors
/// See [`accumulate_scrub_with`].
pub fn accumulate_scrub(
    params: &mut [f32],
    fisher: &mut [f32],
    grads_sq: &[f32],
    average: (Average, u64),
    opts: &ScrubOptions,
    seed: u64,
    par: Par<'_>,
) -> Result<f64, KernelError> {
    let req = Request::new(*opts, seed);
    accumulate_scrub_with(params, fisher, grads_sq, average, &req, par).map(|s| s.trace)
}

/// [`accumulate`] then [`scrub_with`] from the updated Fisher. A read-only pass first computes
/// what the updated Fisher will be (its segments' sums and smallest entries) without storing
/// it, so every check runs before the one pass that writes both buffers.
///
/// # Errors
/// Any error of either; `params` and `fisher` are then untouched.
pub fn accumulate_scrub_with(
    params: &mut [f32],
    fisher: &mut [f32],
    grads_sq: &[f32],
    (average, count): (Average, u64),
    req: &Request<'_>,
    par: Par<'_>,
) -> Result<Scrubbed, KernelError> {
    same_length("fisher", fisher.len(), "params", params.len())?;
    same_length("grads_sq", grads_sq.len(), "params", params.len())?;
    let lengths = segment_lengths(req.segments, params.len())?;
    let w = average.batch_weight(count)?;
    let scale = req.opts.noise_scale()?;
    check_entries("grads_sq", grads_sq, par)?;
    let old: &[f32] = fisher;
    let (summaries, _) = summarize(&lengths, par, |r| {
        let mut updated = [0f32; CHUNK];
        let updated = &mut updated[..r.len()];
        updated.copy_from_slice(&old[r.clone()]);
        simd::accumulate_chunk(updated, &grads_sq[r], w);
        simd::part_of(updated)
    });
    let plan = scale.plan(&summaries)?;
    let trace = summaries.iter().map(|s| s.sum).sum();
    let seed = req.seed;
    let bufs = (params, fisher, grads_sq);
    let stats = if req.stats && !scale.is_zero() {
        Some(with_stats(|hist| {
            map_chunks(bufs, par, |k, (p, f, g)| {
                simd::accumulate_chunk(f, g, w);
                let key = chunk_key(seed, k as u64);
                hist.add(simd::stats_chunk(Some(p), f, &scale, &plan, k * CHUNK, key))
            })
        }))
    } else {
        let n = bufs.0.len();
        map_chunks(bufs, par, |k, (p, f, g)| {
            simd::accumulate_chunk(f, g, w);
            if !scale.is_zero() {
                simd::scrub_chunk(p, f, &scale, &plan, k * CHUNK, chunk_key(seed, k as u64));
            }
        });
        req.stats.then(|| zero_stats(n))
    };
    Ok(Scrubbed { trace, stats })
}

/// The statistics of a scrub that adds nothing: every std 0, none at a bound.
fn zero_stats(n: usize) -> ScrubStats {
    let mut histogram = vec![0; HIST_BINS];
    histogram[0] = n as u64;
    ScrubStats {
        capped: 0,
        energy: 0.0,
        histogram,
    }
}

/// The histogram that chunks add their counts to, in any order (integer sums are exact).
struct SharedHistogram(Mutex<Vec<u64>>);

impl SharedHistogram {
    fn add(&self, (energy, capped, hist): (f64, u64, Box<[u32; HIST_BINS]>)) -> (f64, u64) {
        let mut total = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        for (t, &h) in total.iter_mut().zip(hist.iter()) {
            *t += u64::from(h);
        }
        (energy, capped)
    }
}

/// Runs the per-chunk statistics pass `run` and adds its parts up in chunk order.
fn with_stats(run: impl FnOnce(&SharedHistogram) -> Vec<(f64, u64)>) -> ScrubStats {
    let hist = SharedHistogram(Mutex::new(vec![0; HIST_BINS]));
    let parts = run(&hist);
    ScrubStats {
        capped: parts.iter().map(|p| p.1).sum(),
        energy: parts.iter().map(|p| p.0).sum(),
        histogram: hist.0.into_inner().unwrap_or_else(PoisonError::into_inner),
    }
}

/// The chunk kernels, compiled twice: for the baseline target and with AVX2 and FMA, picked at
/// run time. Both give the same bits (see [`crate::fastmath`]).
mod simd {
    use super::{lane_sum, pieces, NoiseScale, Part, Segment, CHUNK, HIST_BINS, HIST_SHIFT};
    use crate::rng::fill_normal;

    #[inline(always)]
    fn scrub_chunk_body(
        params: &mut [f32],
        fisher: &[f32],
        scale: &NoiseScale,
        plan: &[Segment],
        start: usize,
        key: u64,
    ) {
        // A short last chunk uses the first elements of a full one, so element i's noise
        // depends only on (seed, i).
        let mut noise = [0u32; CHUNK];
        fill_normal(key, &mut noise);
        for (seg, lo, hi) in pieces(plan, start, params.len()) {
            scale.add_noise(seg, &mut params[lo..hi], &fisher[lo..hi], &noise[lo..hi]);
        }
    }

    /// The stds of one chunk, their energy, how many sit at their segment's bound and their
    /// histogram; then, given `params`, the same noise as [`scrub_chunk_body`] added to them.
    #[inline(always)]
    fn stats_chunk_body(
        params: Option<&mut [f32]>,
        fisher: &[f32],
        scale: &NoiseScale,
        plan: &[Segment],
        start: usize,
        key: u64,
    ) -> (f64, u64, Box<[u32; HIST_BINS]>) {
        const WAYS: usize = 4;
        let mut stds = [0f32; CHUNK];
        let mut squares = [0f32; CHUNK];
        let mut capped = 0u64;
        for (seg, lo, hi) in pieces(plan, start, fisher.len()) {
            let piece = &mut stds[lo..hi];
            scale.stds(seg, &fisher[lo..hi], piece);
            let bound = seg.bound;
            capped += piece.iter().map(|&s| u64::from(s >= bound)).sum::<u64>();
            for (q, &s) in squares[lo..hi].iter_mut().zip(piece.iter()) {
                *q = s * s;
            }
        }
        let n = fisher.len();
        // Neighbouring weights often share a std (all of a floor, say): counting them into
        // WAYS histograms in turn keeps one increment from waiting on the one before.
        let mut ways = vec![[0u32; HIST_BINS]; WAYS];
        for (i, &s) in stds[..n].iter().enumerate() {
            ways[i % WAYS][(s.to_bits() >> HIST_SHIFT) as usize] += 1;
        }
        let mut hist = Box::new(ways[0]);
        for way in &ways[1..] {
            for (h, &w) in hist.iter_mut().zip(way.iter()) {
                *h += w;
            }
        }
        if let Some(params) = params {
            let mut noise = [0u32; CHUNK];
            fill_normal(key, &mut noise);
            for ((w, &s), &e) in params.iter_mut().zip(&stds).zip(&noise) {
                *w = s.mul_add(f32::from_bits(e), *w);
            }
        }
        (lane_sum(&squares[..n]), capped, hist)
    }

    /// Sum (as [`lane_sum`] adds it), smallest entry and validity in one pass that vectorises:
    /// the minimum is taken over the bits, which order non-negative floats as their values (a
    /// negative or NaN entry makes the part bad, whatever its bits).
    #[inline(always)]
    fn part_body(values: &[f32]) -> Part {
        const WIDTH: usize = 8;
        let valid = |v: f32| (0.0..=f32::MAX).contains(&v);
        let (mut acc, mut low, mut ok) = ([0f64; WIDTH], [u32::MAX; WIDTH], true);
        let blocks = values.chunks_exact(WIDTH);
        let tail = blocks.remainder();
        for block in blocks {
            for k in 0..WIDTH {
                acc[k] += f64::from(block[k]);
                low[k] = low[k].min(block[k].to_bits());
                ok &= valid(block[k]);
            }
        }
        let tail_sum: f64 = tail.iter().map(|&v| f64::from(v)).sum();
        let tail_low = tail.iter().fold(u32::MAX, |m, v| m.min(v.to_bits()));
        let ok = tail.iter().fold(ok, |ok, &v| ok & valid(v));
        let low = low.iter().fold(tail_low, |m, &b| m.min(b));
        Part {
            sum: acc.iter().sum::<f64>() + tail_sum,
            min: if low == u32::MAX {
                f32::INFINITY
            } else {
                f32::from_bits(low)
            },
            bad: !ok,
        }
    }

    #[inline(always)]
    fn accumulate_chunk_body(fisher: &mut [f32], grads_sq: &[f32], w: f32) {
        let keep = 1.0 - w;
        for (f, &g) in fisher.iter_mut().zip(grads_sq) {
            *f = keep.mul_add(*f, w * g);
        }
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
        (params: &mut [f32], fisher: &[f32], scale: &NoiseScale, plan: &[Segment], start: usize,
         key: u64) -> ());
    dispatch!(stats_chunk, stats_chunk_avx2, stats_chunk_body,
        (params: Option<&mut [f32]>, fisher: &[f32], scale: &NoiseScale, plan: &[Segment],
         start: usize, key: u64) -> (f64, u64, Box<[u32; HIST_BINS]>));
    dispatch!(part_of, part_of_avx2, part_body, (values: &[f32]) -> Part);
    dispatch!(accumulate_chunk, accumulate_chunk_avx2, accumulate_chunk_body,
        (fisher: &mut [f32], grads_sq: &[f32], w: f32) -> ());
}
