//! `fgsf._native`: the thin PyO3 layer over the kernels.
//!
//! It takes 1-D float32 numpy arrays (the Python side hands torch CPU tensors over as zero-copy
//! numpy views), checks what a slice cannot express (writability, aliasing between arrays),
//! releases the GIL and runs the kernel on the package's own rayon pool. Every kernel error
//! becomes a `ValueError` carrying the kernel's message.

use crate::chunks::Par;
use crate::error::KernelError;
use crate::kfac::{self, LinearSlice};
use crate::law::{Law, ScrubOptions};
use crate::rng::{chunk_key, mix64};
use crate::scrub::{self, Average, Request, Scrubbed};
use numpy::{
    BorrowError, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyReadwriteArray1, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use rayon::{ThreadPool, ThreadPoolBuilder};
use std::sync::{Arc, Mutex, PoisonError};

fn value_error(e: &KernelError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

// ---------------------------------------------------------------------------------------------
// The package's generator: a key and a counter. Each call with `seed=None` takes the next
// stream, so `manual_seed(s)` followed by the same calls replays the same noise.

/// torch's default CPU seed, so an unseeded session is reproducible as torch's is.
const DEFAULT_KEY: u64 = 67_280_421_310_721;

static GENERATOR: Mutex<(u64, u64)> = Mutex::new((DEFAULT_KEY, 0));

/// Seeds the generator that `scrub_` uses when `seed=None`.
#[pyfunction]
fn manual_seed(seed: u64) {
    *GENERATOR.lock().unwrap_or_else(PoisonError::into_inner) = (seed, 0);
}

/// Advances the generator and returns the seed of the next noise stream.
#[pyfunction]
fn next_seed() -> u64 {
    let mut g = GENERATOR.lock().unwrap_or_else(PoisonError::into_inner);
    let (key, counter) = *g;
    g.1 = counter.wrapping_add(1);
    mix64(chunk_key(key, counter))
}

/// The generator's state as `(key, counter)`, for checkpoints.
#[pyfunction]
fn get_rng_state() -> (u64, u64) {
    *GENERATOR.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Restores a state from `get_rng_state`.
#[pyfunction]
fn set_rng_state(key: u64, counter: u64) {
    *GENERATOR.lock().unwrap_or_else(PoisonError::into_inner) = (key, counter);
}

// ---------------------------------------------------------------------------------------------
// The thread pool: separate from rayon's global one so that its size can change at run time,
// which a process sharing two cores with PyTorch needs.

static POOL: Mutex<Option<Arc<ThreadPool>>> = Mutex::new(None);

fn build_pool(threads: usize) -> PyResult<Arc<ThreadPool>> {
    ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("fgsf-{i}"))
        .build()
        .map(Arc::new)
        .map_err(|e| {
            PyValueError::new_err(format!("could not start {threads} kernel threads: {e}"))
        })
}

fn pool() -> PyResult<Arc<ThreadPool>> {
    let mut slot = POOL.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(pool) = slot.as_ref() {
        return Ok(Arc::clone(pool));
    }
    // 0 lets rayon read RAYON_NUM_THREADS, or use one thread per core.
    let pool = build_pool(0)?;
    *slot = Some(Arc::clone(&pool));
    Ok(pool)
}

/// Sets the number of kernel threads (1 runs every kernel on the calling thread).
#[pyfunction]
fn set_num_threads(threads: usize) -> PyResult<()> {
    if threads == 0 {
        return Err(PyValueError::new_err("threads must be >= 1, got 0"));
    }
    *POOL.lock().unwrap_or_else(PoisonError::into_inner) = Some(build_pool(threads)?);
    Ok(())
}

/// The number of kernel threads.
#[pyfunction]
fn get_num_threads() -> PyResult<usize> {
    Ok(pool()?.current_num_threads())
}

/// The instruction set the kernels run with on this CPU: "avx2+fma" or "portable".
#[pyfunction]
fn simd_backend() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        return "avx2+fma";
    }
    "portable"
}

// ---------------------------------------------------------------------------------------------
// Buffers.

fn as_array<'a, 'py>(
    obj: &'a Bound<'py, PyAny>,
    name: &str,
) -> PyResult<&'a Bound<'py, PyArray1<f32>>> {
    obj.cast::<PyArray1<f32>>()
        .map_err(|_| PyTypeError::new_err(format!("{name} must be a 1-D float32 numpy array")))
}

/// Byte range of an array's data.
fn span(a: &Bound<'_, PyArray1<f32>>) -> (usize, usize) {
    let start = a.data() as usize;
    (start, start + a.len() * std::mem::size_of::<f32>())
}

/// Refuses any two of `arrays` whose memory overlaps: rust-numpy's borrow check catches one
/// array passed twice, but two numpy views of one torch storage can slip past it.
fn check_disjoint(arrays: &[(&Bound<'_, PyArray1<f32>>, &str)]) -> PyResult<()> {
    for (i, (a, name_a)) in arrays.iter().enumerate() {
        for (b, name_b) in &arrays[i + 1..] {
            let ((a0, a1), (b0, b1)) = (span(a), span(b));
            if a0 < b1 && b0 < a1 {
                return Err(PyValueError::new_err(format!(
                    "{name_a} and {name_b} share memory; they must be separate buffers"
                )));
            }
        }
    }
    Ok(())
}

fn writable<'py>(
    a: &Bound<'py, PyArray1<f32>>,
    name: &str,
) -> PyResult<PyReadwriteArray1<'py, f32>> {
    a.try_readwrite().map_err(|e| match e {
        BorrowError::NotWriteable => {
            PyValueError::new_err(format!("{name} is read-only; it must be writable"))
        }
        _ => PyValueError::new_err(format!("{name} is already in use by another call")),
    })
}

fn readable<'py>(
    a: &Bound<'py, PyArray1<f32>>,
    name: &str,
) -> PyResult<PyReadonlyArray1<'py, f32>> {
    a.try_readonly()
        .map_err(|_| PyValueError::new_err(format!("{name} is being written by another call")))
}

fn contiguous<T>(r: Result<T, numpy::AsSliceError>, name: &str) -> PyResult<T> {
    r.map_err(|_| PyValueError::new_err(format!("{name} must be contiguous")))
}

/// Runs a kernel on the package's pool with the GIL released.
fn on_pool<T: Send>(
    py: Python<'_>,
    kernel: impl FnOnce(Par<'_>) -> Result<T, KernelError> + Send,
) -> PyResult<T> {
    let pool = pool()?;
    py.detach(|| kernel(Par::Pool(&pool)))
        .map_err(|e| value_error(&e))
}

/// The noise law's parameters but λ, read by attribute off the `fgsf.kernels.ScrubOptions`
/// Python hands over (its `relative` is `(floor, samples)` of the relative law, or None for the
/// absolute one): one struct for every kernel that scrubs.
#[derive(FromPyObject)]
struct LawArgs {
    sigma: f64,
    damping: f64,
    power: f64,
    max_std: Option<f64>,
    relative: Option<(f64, f64)>,
}

impl LawArgs {
    fn with_lam(&self, lam: f64) -> ScrubOptions {
        ScrubOptions {
            lam,
            sigma: self.sigma,
            damping: self.damping,
            power: self.power,
            max_std: self.max_std,
            law: self
                .relative
                .map_or(Law::Absolute, |(floor, samples)| Law::Relative {
                    floor,
                    samples,
                }),
        }
    }
}

/// A scrub's statistics as Python gets them: `(capped, energy, histogram)`, or None.
type PyStats<'py> = Option<(u64, f64, Bound<'py, PyArray1<u64>>)>;

fn py_scrubbed(py: Python<'_>, s: Scrubbed) -> (f64, PyStats<'_>) {
    let stats = s
        .stats
        .map(|st| (st.capped, st.energy, PyArray1::from_vec(py, st.histogram)));
    (s.trace, stats)
}

fn average(decay: Option<f64>) -> Average {
    decay.map_or(Average::Mean, |decay| Average::Ema { decay })
}

// ---------------------------------------------------------------------------------------------
// Kernels.

/// Checks the scalar arguments of a scrub without touching any buffer.
///
/// Raises:
///     ValueError: naming the first argument outside its domain.
#[pyfunction]
#[allow(clippy::needless_pass_by_value)] // PyO3 extracts by value
fn check_options(lam: f64, law: LawArgs) -> PyResult<()> {
    law.with_lam(lam)
        .noise_scale()
        .map(|_| ())
        .map_err(|e| value_error(&e))
}

/// Checks an EMA decay (None for a running mean).
#[pyfunction]
#[pyo3(signature = (decay))]
fn check_decay(decay: Option<f64>) -> PyResult<()> {
    average(decay)
        .batch_weight(1)
        .map(|_| ())
        .map_err(|e| value_error(&e))
}

/// Adds Fisher-shaped noise to `params` in place (None: only computes what it would add).
///
/// Args:
///     params: float32 weights, written in place, or None.
///     grads_sq: float32 diagonal Fisher, as long as `params`.
///     lam: see `fgsf.scrub_`.
///     law: the law's other parameters, a `fgsf.kernels.ScrubOptions`.
///     segments: one past the end of each segment (empty: one segment).
///     seed: the noise stream.
///     stats: whether to compute the statistics.
///
/// Returns:
///     Tr(F) = sum(grads_sq) in float64, and `(capped, energy, histogram)` or None.
#[pyfunction]
#[allow(clippy::too_many_arguments, clippy::needless_pass_by_value)] // PyO3 extracts by value
fn scrub_<'py>(
    py: Python<'py>,
    params: Option<&Bound<'py, PyAny>>,
    grads_sq: &Bound<'py, PyAny>,
    lam: f64,
    law: LawArgs,
    segments: Vec<usize>,
    seed: u64,
    stats: bool,
) -> PyResult<(f64, PyStats<'py>)> {
    let req = Request {
        opts: law.with_lam(lam),
        segments: &segments,
        seed,
        stats,
    };
    let out = with_scrub_buffers(params, grads_sq, |p, g| {
        on_pool(py, |par| scrub::scrub_with(p, g, &req, par))
    })?;
    Ok(py_scrubbed(py, out))
}

/// Checks `params` (optional, written) and `grads_sq` (read) as a scrub's buffers, and runs
/// `scrub` on their slices.
fn with_scrub_buffers<T>(
    params: Option<&Bound<'_, PyAny>>,
    grads_sq: &Bound<'_, PyAny>,
    scrub: impl FnOnce(Option<&mut [f32]>, &[f32]) -> PyResult<T>,
) -> PyResult<T> {
    let g = as_array(grads_sq, "grads_sq")?;
    let p = params.map(|p| as_array(p, "params")).transpose()?;
    if let Some(p) = p {
        check_disjoint(&[(p, "params"), (g, "grads_sq")])?;
    }
    let mut p = p.map(|p| writable(p, "params")).transpose()?;
    let g = readable(g, "grads_sq")?;
    let p = p
        .as_mut()
        .map(|p| contiguous(p.as_slice_mut(), "params"))
        .transpose()?;
    let g = contiguous(g.as_slice(), "grads_sq")?;
    scrub(p, g)
}

/// [`scrub_`] on the `len(lams)` equal rows of `params` and `grads_sq` (flat views of `[K, P]`
/// buffers): row k with `lams[k]` and the noise stream `seeds[k]`, exactly as `scrub_` on that
/// row alone. Every row is checked before any is written.
///
/// Returns:
///     Per row, what `scrub_` returns.
#[pyfunction]
#[allow(clippy::too_many_arguments, clippy::needless_pass_by_value)] // PyO3 extracts by value
fn scrub_rows_<'py>(
    py: Python<'py>,
    params: Option<&Bound<'py, PyAny>>,
    grads_sq: &Bound<'py, PyAny>,
    lams: Vec<f64>,
    law: LawArgs,
    segments: Vec<usize>,
    seeds: Vec<u64>,
    stats: bool,
) -> PyResult<Vec<(f64, PyStats<'py>)>> {
    if seeds.len() != lams.len() {
        return Err(PyValueError::new_err(format!(
            "seeds has {} entries but lams has {}; one per row",
            seeds.len(),
            lams.len()
        )));
    }
    let reqs: Vec<Request<'_>> = lams
        .iter()
        .zip(&seeds)
        .map(|(&lam, &seed)| Request {
            opts: law.with_lam(lam),
            segments: &segments,
            seed,
            stats,
        })
        .collect();
    let out = with_scrub_buffers(params, grads_sq, |p, g| {
        on_pool(py, |par| scrub::scrub_rows(p, g, &reqs, par))
    })?;
    Ok(out.into_iter().map(|s| py_scrubbed(py, s)).collect())
}

/// Folds a batch of squared gradients into a Fisher buffer in place.
///
/// Args:
///     fisher: float32 running Fisher, written in place.
///     grads_sq: float32 batch, as long as `fisher`.
///     count: batches already in `fisher` (0 replaces it).
///     decay: EMA decay in [0, 1), or None for a running mean.
///
/// Returns:
///     The new Tr(F), in float64.
#[pyfunction]
fn accumulate_(
    py: Python<'_>,
    fisher: &Bound<'_, PyAny>,
    grads_sq: &Bound<'_, PyAny>,
    count: u64,
    decay: Option<f64>,
) -> PyResult<f64> {
    let (f, g) = (as_array(fisher, "fisher")?, as_array(grads_sq, "grads_sq")?);
    check_disjoint(&[(f, "fisher"), (g, "grads_sq")])?;
    let (mut f, g) = (writable(f, "fisher")?, readable(g, "grads_sq")?);
    let (f, g) = (
        contiguous(f.as_slice_mut(), "fisher")?,
        contiguous(g.as_slice(), "grads_sq")?,
    );
    on_pool(py, |par| {
        scrub::accumulate(f, g, average(decay), count, par)
    })
}

/// `accumulate_` then `scrub_` from the updated Fisher, in one pass that writes.
///
/// Returns:
///     The new Tr(F) in float64, and the statistics as `scrub_` gives them.
#[pyfunction]
#[allow(clippy::too_many_arguments, clippy::needless_pass_by_value)] // PyO3 extracts by value
fn accumulate_scrub_<'py>(
    py: Python<'py>,
    params: &Bound<'py, PyAny>,
    fisher: &Bound<'py, PyAny>,
    grads_sq: &Bound<'py, PyAny>,
    count: u64,
    decay: Option<f64>,
    lam: f64,
    law: LawArgs,
    segments: Vec<usize>,
    seed: u64,
    stats: bool,
) -> PyResult<(f64, PyStats<'py>)> {
    let (p, f, g) = (
        as_array(params, "params")?,
        as_array(fisher, "fisher")?,
        as_array(grads_sq, "grads_sq")?,
    );
    check_disjoint(&[(p, "params"), (f, "fisher"), (g, "grads_sq")])?;
    let (mut p, mut f, g) = (
        writable(p, "params")?,
        writable(f, "fisher")?,
        readable(g, "grads_sq")?,
    );
    let p = contiguous(p.as_slice_mut(), "params")?;
    let f = contiguous(f.as_slice_mut(), "fisher")?;
    let g = contiguous(g.as_slice(), "grads_sq")?;
    let req = Request {
        opts: law.with_lam(lam),
        segments: &segments,
        seed,
        stats,
    };
    let out = on_pool(py, |par| {
        scrub::accumulate_scrub_with(p, f, g, (average(decay), count), &req, par)
    })?;
    Ok(py_scrubbed(py, out))
}

/// `(factor + damping·I)^(-1/4)` of a symmetric PSD float64 matrix (faer eigendecomposition),
/// each damped eigenvalue raised to at least `floor`, each root capped at `cap`.
///
/// Raises:
///     ValueError: when the factor is not square, finite, symmetric or PSD, or is singular
///         with no damping and no cap.
#[pyfunction]
#[pyo3(signature = (factor, damping, cap=None, floor=0.0))]
#[allow(clippy::needless_pass_by_value)] // PyO3 hands extracted arrays over by value
fn kfac_root<'py>(
    py: Python<'py>,
    factor: PyReadonlyArray2<'py, f64>,
    damping: f64,
    cap: Option<f64>,
    floor: f64,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (n, m) = (factor.shape()[0], factor.shape()[1]);
    if n != m {
        return Err(PyValueError::new_err(format!(
            "factor must be square, got {n} × {m}"
        )));
    }
    let values = contiguous(factor.as_slice(), "factor")?;
    let root = py
        .detach(|| kfac::inverse_fourth_root("factor", values, n, damping, cap, floor))
        .map_err(|e| value_error(&e))?;
    PyArray1::from_vec(py, root).reshape([n, n])
}

/// Adds `scale · root_g · E · root_a` to one nn.Linear's weight and bias in `params`.
///
/// Args:
///     params: the float32 flat buffer, written in place.
///     weight, bias: offsets of the `[rows, cols]` weight and the bias (None: no bias).
///     root_g, root_a: float32 roots, flattened `rows × rows` and `(cols+1) × (cols+1)`.
///     scale: `c = (λσ²)^(1/4)`.
///     seed: the noise stream.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn kfac_scrub_(
    py: Python<'_>,
    params: &Bound<'_, PyAny>,
    weight: usize,
    bias: Option<usize>,
    rows: usize,
    cols: usize,
    root_g: &Bound<'_, PyAny>,
    root_a: &Bound<'_, PyAny>,
    scale: f64,
    seed: u64,
) -> PyResult<()> {
    let (p, g, a) = (
        as_array(params, "params")?,
        as_array(root_g, "root_g")?,
        as_array(root_a, "root_a")?,
    );
    check_disjoint(&[(p, "params"), (g, "root_g"), (a, "root_a")])?;
    let (mut p, g, a) = (
        writable(p, "params")?,
        readable(g, "root_g")?,
        readable(a, "root_a")?,
    );
    let p = contiguous(p.as_slice_mut(), "params")?;
    let (g, a) = (
        contiguous(g.as_slice(), "root_g")?,
        contiguous(a.as_slice(), "root_a")?,
    );
    let layer = LinearSlice {
        weight,
        bias,
        rows,
        cols,
    };
    py.detach(|| kfac::kron_scrub(p, layer, g, a, scale as f32, seed))
        .map_err(|e| value_error(&e))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(scrub_, m)?)?;
    m.add_function(wrap_pyfunction!(scrub_rows_, m)?)?;
    m.add_function(wrap_pyfunction!(accumulate_, m)?)?;
    m.add_function(wrap_pyfunction!(accumulate_scrub_, m)?)?;
    m.add_function(wrap_pyfunction!(kfac_root, m)?)?;
    m.add_function(wrap_pyfunction!(kfac_scrub_, m)?)?;
    m.add_function(wrap_pyfunction!(check_options, m)?)?;
    m.add_function(wrap_pyfunction!(check_decay, m)?)?;
    m.add_function(wrap_pyfunction!(manual_seed, m)?)?;
    m.add_function(wrap_pyfunction!(next_seed, m)?)?;
    m.add_function(wrap_pyfunction!(get_rng_state, m)?)?;
    m.add_function(wrap_pyfunction!(set_rng_state, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(simd_backend, m)?)?;
    m.add("CHUNK", crate::rng::CHUNK)?;
    m.add("HIST_SHIFT", scrub::HIST_SHIFT)?;
    // The commit the extension was built from (build.rs), None outside a checkout.
    let commit = env!("FGSF_BUILD_COMMIT");
    m.add("BUILD_COMMIT", (!commit.is_empty()).then_some(commit))?;
    m.add(
        "BUILD_DIRTY",
        env!("FGSF_BUILD_DIRTY").parse::<u8>().ok().map(|d| d == 1),
    )?;
    Ok(())
}
