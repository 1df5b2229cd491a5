//! Kronecker-factored scrub of one `nn.Linear` layer.
//!
//! For a layer with input `a` (a 1 appended for the bias) and output gradient `g`, K-FAC
//! approximates the Fisher of `vec([W b])` by `A ⊗ G`, `A = E[a aᵀ]`, `G = E[g gᵀ]`. Its inverse
//! fourth root is `A^(-1/4) ⊗ G^(-1/4)`, so the noise `c · F^(-1/4) e` is the matrix
//! `N = c · G^(-1/4) · E · A^(-1/4)` with `E` standard normal: covariance `c² (A ⊗ G)^(-1/2)`.
//!
//! [`inverse_fourth_root`] takes a damped factor's root from faer's self-adjoint
//! eigendecomposition, in f64: factors span many decades and the noise is largest along the
//! smallest eigenvalues, exactly where f32 (relative error ~1e-7 of the largest) would be
//! noise itself. [`kron_scrub`] applies a noise draw in place, in f32 like the weights, on the
//! calling thread (`Par::Seq`), so a seed gives the same bits for any thread count.

use crate::error::KernelError;
use crate::rng::{chunk_key, fill_normal, CHUNK};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatRef, Par, Side};

/// Where one `nn.Linear` sits in a flat parameter buffer (torch's row-major `[rows, cols]`
/// weight, then its bias).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinearSlice {
    pub weight: usize,
    pub bias: Option<usize>,
    pub rows: usize,
    pub cols: usize,
}

fn factor_error(name: &'static str, reason: String) -> KernelError {
    KernelError::InvalidFactor { name, reason }
}

/// Checks the scalars of [`inverse_fourth_root`].
fn check_root_scalars(damping: f64, cap: Option<f64>, floor: f64) -> Result<(), KernelError> {
    let scalar = crate::law::require;
    let nonneg = |v: f64| v.is_finite() && v >= 0.0;
    scalar("damping", damping, nonneg(damping), "finite and >= 0")?;
    scalar("floor", floor, nonneg(floor), "finite and >= 0")?;
    if let Some(cap) = cap {
        scalar("cap", cap, cap.is_finite() && cap > 0.0, "finite and > 0")?;
    }
    Ok(())
}

/// `(M + damping·I)^(-1/4)` of a symmetric positive semi-definite `n × n` matrix, each damped
/// eigenvalue first raised to at least `floor` (the relative law's floor, 0 for none) and each
/// root capped at `cap`; row-major (it is symmetric).
///
/// # Errors
/// When `m` is not `n × n`, not finite, not symmetric (relative 1e-5), has an eigenvalue below
/// `-1e-9 · n · λ_max` (not PSD beyond rounding), or has a zero eigenvalue with no damping
/// and no cap (an infinite root); or when `damping`/`cap` are out of range.
pub fn inverse_fourth_root(
    name: &'static str,
    m: &[f64],
    n: usize,
    damping: f64,
    cap: Option<f64>,
    floor: f64,
) -> Result<Vec<f64>, KernelError> {
    if m.len() != n * n || n == 0 {
        return Err(factor_error(
            name,
            format!(
                "must be a non-empty square matrix of {n} × {n}, got {} values",
                m.len()
            ),
        ));
    }
    check_root_scalars(damping, cap, floor)?;
    if let Some(i) = m.iter().position(|x| !x.is_finite()) {
        return Err(factor_error(
            name,
            format!("must be finite, got {} at ({}, {})", m[i], i / n, i % n),
        ));
    }
    let scale = m.iter().fold(0.0f64, |acc, x| acc.max(x.abs()));
    for i in 0..n {
        for j in 0..i {
            if (m[i * n + j] - m[j * n + i]).abs() > 1e-5 * scale {
                return Err(factor_error(
                    name,
                    format!(
                        "must be symmetric, but ({i}, {j}) = {} and ({j}, {i}) = {}",
                        m[i * n + j],
                        m[j * n + i]
                    ),
                ));
            }
        }
    }
    let evd = MatRef::from_row_major_slice(m, n, n)
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| factor_error(name, format!("eigendecomposition failed: {e:?}")))?;
    let (s, u) = (evd.S().column_vector(), evd.U());
    let largest = (0..n).fold(0.0f64, |acc, i| acc.max(s[i].abs()));
    let mut roots = vec![0.0; n];
    for i in 0..n {
        if s[i] < -1e-9 * n as f64 * largest {
            return Err(factor_error(
                name,
                format!(
                    "must be positive semi-definite, but has eigenvalue {:e}",
                    s[i]
                ),
            ));
        }
        let x = (s[i].max(0.0) + damping).max(floor);
        let root = 1.0 / x.sqrt().sqrt();
        roots[i] = match cap {
            Some(cap) => root.min(cap),
            None if x == 0.0 => {
                return Err(factor_error(
                    name,
                    "is singular; give damping > 0, a floor or a cap".to_owned(),
                ))
            }
            None => root,
        };
    }
    // U diag(r) Uᵀ = X Xᵀ with X = U diag(√r): only the lower triangle is computed (half the
    // flops of a full product), then mirrored.
    let x = Mat::from_fn(n, n, |i, j| u[(i, j)] * roots[j].sqrt());
    let mut out = Mat::<f64>::zeros(n, n);
    triangular::matmul(
        out.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        x.as_ref(),
        BlockStructure::Rectangular,
        x.transpose(),
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    Ok((0..n * n)
        .map(|k| {
            let (i, j) = (k / n, k % n);
            out[(i.max(j), i.min(j))]
        })
        .collect())
}

/// Adds `scale · root_g · E · root_a` to the layer's `[W b]` in `params`, E ~ N(0, 1) drawn
/// from stream `seed` in row-major order of the `rows × k` matrix, `k = cols + 1` with a bias
/// (its column last) and `k = cols` without.
///
/// # Errors
/// When the layer does not fit in `params`, its weight and bias overlap, the roots have the
/// wrong size or are not finite, or `scale` is negative or not finite. Nothing is written then.
pub fn kron_scrub(
    params: &mut [f32],
    layer: LinearSlice,
    root_g: &[f32],
    root_a: &[f32],
    scale: f32,
    seed: u64,
) -> Result<(), KernelError> {
    let LinearSlice {
        weight,
        bias,
        rows,
        cols,
    } = layer;
    let k = cols + usize::from(bias.is_some());
    let fits = |start: usize, len: usize| {
        start
            .checked_add(len)
            .is_some_and(|end| end <= params.len())
    };
    if rows == 0 || cols == 0 || !fits(weight, rows * cols) || bias.is_some_and(|b| !fits(b, rows))
    {
        return Err(factor_error(
            "layer",
            format!(
                "{layer:?} does not fit in params of {} elements",
                params.len()
            ),
        ));
    }
    if let Some(b) = bias {
        if b < weight + rows * cols && weight < b + rows {
            return Err(factor_error(
                "layer",
                format!("{layer:?}: weight and bias overlap"),
            ));
        }
    }
    for (name, root, n) in [("root_g", root_g, rows), ("root_a", root_a, k)] {
        if root.len() != n * n {
            return Err(KernelError::LengthMismatch {
                name,
                len: root.len(),
                other: "its layer dimension squared",
                other_len: n * n,
            });
        }
        if let Some(i) = root.iter().position(|x| !x.is_finite()) {
            return Err(factor_error(
                name,
                format!("must be finite, got {} at flat index {i}", root[i]),
            ));
        }
    }
    if !(scale.is_finite() && scale >= 0.0) {
        return Err(KernelError::InvalidScalar {
            name: "scale",
            value: f64::from(scale),
            expected: "finite and >= 0",
        });
    }
    if scale == 0.0 {
        return Ok(());
    }
    let e = normal_matrix(seed, rows, k);
    let mut right = Mat::<f32>::zeros(rows, k);
    matmul(
        right.as_mut(),
        Accum::Replace,
        e.as_ref(),
        MatRef::from_row_major_slice(root_a, k, k),
        1.0,
        Par::Seq,
    );
    let mut noise = Mat::<f32>::zeros(rows, k);
    matmul(
        noise.as_mut(),
        Accum::Replace,
        MatRef::from_row_major_slice(root_g, rows, rows),
        right.as_ref(),
        scale,
        Par::Seq,
    );
    for i in 0..rows {
        let row = &mut params[weight + i * cols..weight + (i + 1) * cols];
        for (j, w) in row.iter_mut().enumerate() {
            *w += noise[(i, j)];
        }
    }
    if let Some(b) = bias {
        for i in 0..rows {
            params[b + i] += noise[(i, cols)];
        }
    }
    Ok(())
}

/// A `rows × cols` standard normal matrix: element `(i, j)` is draw `i·cols + j` of `seed`'s
/// chunked stream (see [`crate::rng`]).
fn normal_matrix(seed: u64, rows: usize, cols: usize) -> Mat<f32> {
    let total = rows * cols;
    let mut draws = Vec::with_capacity(total.div_ceil(CHUNK) * CHUNK);
    let mut chunk = [0u32; CHUNK];
    for c in 0..total.div_ceil(CHUNK) {
        fill_normal(chunk_key(seed, c as u64), &mut chunk);
        draws.extend(chunk.iter().map(|&bits| f32::from_bits(bits)));
    }
    Mat::from_fn(rows, cols, |i, j| draws[i * cols + j])
}
