//! Criterion benches of the diagonal kernels, one thread, reported per element.
//!
//! `cargo bench --bench scrub`; `FGSF_BENCH_THREADS=2` runs them on a two-thread pool instead;
//! `python benches/criterion_table.py` prints the results as ns per element.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fgsf::{accumulate, accumulate_scrub, scrub, Average, Par, ScrubOptions};
use std::hint::black_box;
use std::time::Duration;

const SIZES: [usize; 4] = [10_000, 150_000, 1_000_000, 10_000_000];

fn pool() -> rayon::ThreadPool {
    let threads = std::env::var("FGSF_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool")
}

/// Squared gradients spread over eight orders of magnitude, like a critic's.
fn fisher_like(n: usize) -> Vec<f32> {
    (0..n).map(|i| 10f32.powi((i % 9) as i32 - 6)).collect()
}

fn bench_kernels(c: &mut Criterion) {
    let pool = pool();
    let opts = ScrubOptions {
        max_std: Some(0.01),
        ..ScrubOptions::new(5e-7)
    };
    let mut group = c.benchmark_group("diagonal");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for n in SIZES {
        let grads_sq = fisher_like(n);
        let mut params = vec![0f32; n];
        let mut fisher = fisher_like(n);
        group.throughput(Throughput::Elements(n as u64));
        group.bench_with_input(BenchmarkId::new("scrub", n), &n, |b, _| {
            b.iter(|| {
                scrub(
                    black_box(&mut params),
                    black_box(&grads_sq),
                    &opts,
                    7,
                    Par::Pool(&pool),
                )
            });
        });
        group.bench_with_input(BenchmarkId::new("accumulate", n), &n, |b, _| {
            b.iter(|| {
                accumulate(
                    black_box(&mut fisher),
                    black_box(&grads_sq),
                    Average::Mean,
                    3,
                    Par::Pool(&pool),
                )
            });
        });
        group.bench_with_input(BenchmarkId::new("accumulate_scrub", n), &n, |b, _| {
            b.iter(|| {
                accumulate_scrub(
                    &mut params,
                    &mut fisher,
                    black_box(&grads_sq),
                    (Average::Mean, 3),
                    &opts,
                    7,
                    Par::Pool(&pool),
                )
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench_kernels);
criterion_main!(benches);
