//! The Kronecker-factored kernels against closed forms, and their refusals.

use fgsf::{inverse_fourth_root, kron_scrub, KernelError, LinearSlice};

/// A symmetric PSD matrix with known spectrum: Q diag(values) Qᵀ for a Householder Q.
fn with_spectrum(values: &[f64]) -> Vec<f64> {
    let n = values.len();
    let v: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
    let vv: f64 = v.iter().map(|x| x * x).sum();
    let q = |i: usize, j: usize| f64::from(u8::from(i == j)) - 2.0 * v[i] * v[j] / vv;
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            m[i * n + j] = (0..n).map(|k| q(i, k) * values[k] * q(j, k)).sum();
        }
    }
    m
}

fn matmul(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    let mut out = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            out[i * n + j] = (0..n).map(|k| a[i * n + k] * b[k * n + j]).sum();
        }
    }
    out
}

#[test]
fn the_root_to_the_fourth_power_inverts_the_damped_factor() {
    let n = 5;
    let m = with_spectrum(&[4.0, 1.0, 0.25, 1e-3, 0.0]);
    let damping = 1e-4;
    let r = inverse_fourth_root("A", &m, n, damping, None, 0.0).unwrap();
    let r4 = matmul(&matmul(&r, &r, n), &matmul(&r, &r, n), n);
    let damped: Vec<f64> = (0..n * n)
        .map(|k| m[k] + if k % (n + 1) == 0 { damping } else { 0.0 })
        .collect();
    let identity = matmul(&r4, &damped, n);
    for i in 0..n {
        for j in 0..n {
            let want = f64::from(u8::from(i == j));
            assert!(
                (identity[i * n + j] - want).abs() < 1e-8,
                "({i}, {j}): {}",
                identity[i * n + j]
            );
        }
    }
}

#[test]
fn the_cap_bounds_every_eigen_root() {
    let m = with_spectrum(&[16.0, 0.0, 1e-12]);
    let capped = inverse_fourth_root("A", &m, 3, 0.0, Some(2.0), 0.0).unwrap();
    // Eigen-roots 0.5, 2 (capped from ∞) and 2 (capped from 1000): trace 4.5.
    let trace: f64 = (0..3).map(|i| capped[i * 3 + i]).sum();
    assert!((trace - 4.5).abs() < 1e-9, "{trace}");
}

#[test]
fn bad_factors_are_refused_by_name() {
    let err = |m: &[f64], n: usize, damping: f64| {
        inverse_fourth_root("G", m, n, damping, None, 0.0)
            .unwrap_err()
            .to_string()
    };
    assert!(err(&[1.0, 2.0, 3.0], 2, 0.0).contains("square matrix of 2 × 2, got 3 values"));
    assert!(err(&[1.0, f64::NAN, f64::NAN, 1.0], 2, 0.0).contains("finite, got NaN at (0, 1)"));
    assert!(err(&[1.0, 0.5, 0.0, 1.0], 2, 0.0).contains("symmetric"));
    assert!(err(&with_spectrum(&[1.0, -0.5]), 2, 0.0)
        .contains("positive semi-definite, but has eigenvalue -5e-1"));
    assert!(err(&with_spectrum(&[1.0, 0.0]), 2, 0.0).contains("singular"));
    assert!(matches!(
        inverse_fourth_root("G", &[1.0], 1, -1.0, None, 0.0),
        Err(KernelError::InvalidScalar {
            name: "damping",
            ..
        })
    ));
}

#[test]
fn kron_scrub_with_identity_roots_adds_scaled_standard_normals() {
    let (rows, cols) = (64, 63);
    let eye = |n: usize| {
        (0..n * n)
            .map(|k| if k % (n + 1) == 0 { 1.0f32 } else { 0.0 })
            .collect::<Vec<_>>()
    };
    let layer = LinearSlice {
        weight: 3,
        bias: Some(3 + rows * cols),
        rows,
        cols,
    };
    let mut params = vec![0.0f32; 3 + rows * cols + rows + 2];
    kron_scrub(&mut params, layer, &eye(rows), &eye(cols + 1), 0.5, 7).unwrap();
    assert_eq!(&params[..3], &[0.0; 3]);
    assert_eq!(&params[params.len() - 2..], &[0.0; 2]);
    let noise = &params[3..3 + rows * cols + rows];
    let var = noise.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>() / noise.len() as f64;
    // 4096 draws: the variance 0.25 is known to ±3·0.25·√(2/4096) ≈ ±0.017.
    assert!((var - 0.25).abs() < 0.017, "{var}");
    let mut again = vec![0.0f32; params.len()];
    kron_scrub(&mut again, layer, &eye(rows), &eye(cols + 1), 0.5, 7).unwrap();
    assert_eq!(again, params, "one seed, one draw");
}

#[test]
fn kron_scrub_refuses_bad_layouts_and_writes_nothing() {
    let eye = |n: usize| {
        (0..n * n)
            .map(|k| if k % (n + 1) == 0 { 1.0f32 } else { 0.0 })
            .collect::<Vec<_>>()
    };
    let mut params = vec![1.0f32; 10];
    let cases = [
        (
            LinearSlice {
                weight: 0,
                bias: Some(9),
                rows: 2,
                cols: 4,
            },
            eye(2),
            eye(5),
            "does not fit",
        ),
        (
            LinearSlice {
                weight: 0,
                bias: Some(7),
                rows: 2,
                cols: 4,
            },
            eye(2),
            eye(5),
            "overlap",
        ),
        (
            LinearSlice {
                weight: 0,
                bias: Some(8),
                rows: 2,
                cols: 4,
            },
            eye(3),
            eye(5),
            "root_g has 9 elements",
        ),
        (
            LinearSlice {
                weight: 0,
                bias: Some(8),
                rows: 2,
                cols: 4,
            },
            vec![f32::INFINITY; 4],
            eye(5),
            "root_g must be finite",
        ),
    ];
    for (layer, g, a, message) in cases {
        let e = kron_scrub(&mut params, layer, &g, &a, 1.0, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains(message), "{e}");
    }
    assert!(params.iter().all(|&x| x == 1.0));
}
