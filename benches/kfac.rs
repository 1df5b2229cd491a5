//! Criterion: the K-FAC factor root (faer eigendecomposition + reconstruction) at the layer
//! sizes of SAC networks, and one Kronecker noise draw on a 256 × 256 layer.
//!
//!     cargo bench --bench kfac

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use fgsf::{inverse_fourth_root, kron_scrub, LinearSlice};
use std::hint::black_box;

/// A factor like K-FAC's A: mean of `batch` outer products of pseudo-random activations.
fn factor(n: usize, batch: usize) -> Vec<f64> {
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let rows: Vec<f64> = (0..n * batch)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect();
    let mut m = vec![0.0; n * n];
    for b in 0..batch {
        let a = &rows[b * n..(b + 1) * n];
        for i in 0..n {
            for j in 0..n {
                m[i * n + j] += a[i] * a[j] / batch as f64;
            }
        }
    }
    m
}

fn roots(c: &mut Criterion) {
    let mut group = c.benchmark_group("kfac_root");
    for n in [64, 256, 1024] {
        let m = factor(n, 256);
        group.sample_size(if n >= 1024 { 10 } else { 30 });
        group.bench_with_input(BenchmarkId::from_parameter(n), &m, |b, m| {
            b.iter(|| inverse_fourth_root("A", black_box(m), n, 1e-4, None, 0.0).unwrap());
        });
    }
    group.finish();
}

fn noise(c: &mut Criterion) {
    let (rows, cols) = (256, 256);
    let root_g: Vec<f32> = inverse_fourth_root("G", &factor(rows, 256), rows, 1e-4, None, 0.0)
        .unwrap()
        .iter()
        .map(|&x| x as f32)
        .collect();
    let root_a: Vec<f32> =
        inverse_fourth_root("A", &factor(cols + 1, 256), cols + 1, 1e-4, None, 0.0)
            .unwrap()
            .iter()
            .map(|&x| x as f32)
            .collect();
    let layer = LinearSlice {
        weight: 0,
        bias: Some(rows * cols),
        rows,
        cols,
    };
    let mut params = vec![0.0f32; rows * cols + rows];
    c.bench_function("kron_scrub/256x256", |b| {
        b.iter(|| kron_scrub(&mut params, layer, &root_g, &root_a, 1e-3, 7).unwrap());
    });
}

criterion_group!(benches, roots, noise);
criterion_main!(benches);
