//! Statistical and contract tests of the diagonal kernels.
//!
//! Tolerances: a sample mean of m draws with std s is off by more than 5·s/√m, or a sample
//! variance by more than 5·√(2/m) relative, with probability below 1e-6 for normal noise. The
//! seeds are fixed, so each check is deterministic; the bound says how wrong the kernel would
//! have to be before a seed could hide it.

use fgsf::{
    accumulate, accumulate_scrub, scrub, scrub_rows, scrub_with, Average, KernelError, Par,
    Request, ScrubOptions, PARALLEL_MIN_LEN,
};
use rayon::ThreadPoolBuilder;

const M: usize = 200_000; // draws per Fisher level

/// Fisher levels, each repeated `M` times, interleaved so every chunk sees every level.
fn levels_buffer(levels: &[f32]) -> Vec<f32> {
    (0..levels.len() * M)
        .map(|i| levels[i % levels.len()])
        .collect()
}

/// Per level: (mean, variance) of `params` in f64.
fn moments_per_level(params: &[f32], n_levels: usize) -> Vec<(f64, f64)> {
    (0..n_levels)
        .map(|k| {
            let xs: Vec<f64> = params
                .iter()
                .skip(k)
                .step_by(n_levels)
                .map(|&x| f64::from(x))
                .collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (xs.len() - 1) as f64;
            (mean, var)
        })
        .collect()
}

fn expected_std(opts: &ScrubOptions, f: f32) -> f64 {
    let c = (opts.lam * opts.sigma * opts.sigma).powf(0.25);
    let s = c * (f64::from(f) + f64::from(opts.damping as f32)).powf(opts.power);
    opts.max_std.map_or(s, |m| s.min(m))
}

fn check_noise(opts: &ScrubOptions, levels: &[f32]) {
    let fisher = levels_buffer(levels);
    let mut params = vec![0f32; fisher.len()];
    scrub(&mut params, &fisher, opts, 11, Par::Seq).unwrap();
    for (&f, (mean, var)) in levels.iter().zip(moments_per_level(&params, levels.len())) {
        let s = expected_std(opts, f);
        assert!(
            mean.abs() < 5.0 * s / (M as f64).sqrt(),
            "F={f}: mean {mean}, std {s}"
        );
        let rel = var / (s * s) - 1.0;
        assert!(
            rel.abs() < 5.0 * (2.0 / M as f64).sqrt(),
            "F={f}: var {var} vs {}",
            s * s
        );
    }
}

#[test]
fn noise_std_follows_the_fisher_at_every_level() {
    let levels = [0.0, 1e-6, 1e-3, 1.0, 1e3, 1e6];
    check_noise(&ScrubOptions::new(5e-7), &levels);
    check_noise(
        &ScrubOptions {
            sigma: 3.0,
            damping: 1e-4,
            ..ScrubOptions::new(2e-3)
        },
        &levels,
    );
}

#[test]
fn power_selects_the_exponent() {
    let levels = [1e-4, 1e-2, 1.0, 1e2];
    for power in [-0.5, -0.3, -1.0, 0.0] {
        check_noise(
            &ScrubOptions {
                power,
                ..ScrubOptions::new(1e-3)
            },
            &levels,
        );
    }
}

#[test]
fn max_std_caps_the_noise() {
    // With damping 1e-8 the uncapped std at F = 0 is 0.0266 · 100 = 2.66; the cap binds on the
    // first two levels only.
    let opts = ScrubOptions {
        max_std: Some(0.01),
        ..ScrubOptions::new(5e-7)
    };
    check_noise(&opts, &[0.0, 1e-2, 1e2]);
    assert_eq!(expected_std(&opts, 0.0), 0.01);
    assert!(expected_std(&opts, 1e2) < 0.01);
}

#[test]
fn noise_is_standard_normal_and_uncorrelated() {
    let n = 1 << 22;
    let fisher = vec![1.0f32 - 1e-8; n]; // F + damping = 1: the noise itself, times c = 1
    let mut e = vec![0f32; n];
    scrub(&mut e, &fisher, &ScrubOptions::new(1.0), 3, Par::Seq).unwrap();
    let x: Vec<f64> = e.iter().map(|&v| f64::from(v)).collect();
    let nf = n as f64;
    let m = |k: i32| x.iter().map(|v| v.powi(k)).sum::<f64>() / nf;
    // Standard errors of the moments of N(0, 1): √(k!!-type)/√n; 5σ bounds.
    assert!(m(1).abs() < 5.0 / nf.sqrt());
    assert!((m(2) - 1.0).abs() < 5.0 * 2f64.sqrt() / nf.sqrt());
    assert!(m(3).abs() < 5.0 * 15f64.sqrt() / nf.sqrt());
    assert!((m(4) - 3.0).abs() < 5.0 * 96f64.sqrt() / nf.sqrt());
    // Tails: P(|e| > 3) = 0.0026998 for a normal.
    let tail = x.iter().filter(|v| v.abs() > 3.0).count() as f64 / nf;
    let p = 0.002_699_8;
    assert!(
        (tail - p).abs() < 5.0 * (p * (1.0 - p) / nf).sqrt(),
        "tail {tail}"
    );
    // Neighbours, Box–Muller partners (half a chunk apart) and their squares.
    let half = fgsf::rng::CHUNK / 2;
    for (lag, square) in [
        (1, false),
        (16, false),
        (half, false),
        (half, true),
        (fgsf::rng::CHUNK, false),
    ] {
        let f = |v: f64| if square { v * v - 1.0 } else { v };
        let r = (0..n - lag).map(|i| f(x[i]) * f(x[i + lag])).sum::<f64>() / (n - lag) as f64;
        let scale = if square { 2.0 } else { 1.0 };
        assert!(
            r.abs() < 5.0 * scale / nf.sqrt(),
            "lag {lag} (squared: {square}): {r}"
        );
    }
}

#[test]
fn trace_is_the_float64_sum() {
    for n in [0, 1, 7, 4099, PARALLEL_MIN_LEN + 5] {
        let fisher: Vec<f32> = (0..n).map(|i| (i % 97) as f32 * 0.37 + 1e-3).collect();
        let want: f64 = fisher.iter().map(|&f| f64::from(f)).sum();
        let mut params = vec![0f32; n];
        let got = scrub(&mut params, &fisher, &ScrubOptions::new(1e-6), 0, Par::Seq).unwrap();
        assert!(
            (got - want).abs() <= 1e-12 * want.max(1.0),
            "n={n}: {got} vs {want}"
        );
        let zero = scrub(&mut params, &fisher, &ScrubOptions::new(0.0), 0, Par::Seq).unwrap();
        assert_eq!(zero, got, "the lam=0 path sums the same way");
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let pools: Vec<_> = [1, 2, 3]
        .iter()
        .map(|&t| ThreadPoolBuilder::new().num_threads(t).build().unwrap())
        .collect();
    for n in [PARALLEL_MIN_LEN - 1, PARALLEL_MIN_LEN * 3 + 4099] {
        let fisher: Vec<f32> = (0..n).map(|i| ((i * 31) % 1000) as f32 * 1e-3).collect();
        let opts = ScrubOptions::new(1e-5);
        let run = |par: Par<'_>| {
            let mut p = vec![0.5f32; n];
            let mut f = fisher.clone();
            let t1 = scrub(&mut p, &fisher, &opts, 42, par).unwrap();
            let t2 = accumulate_scrub(&mut p, &mut f, &fisher, (Average::Mean, 2), &opts, 43, par)
                .unwrap();
            let t3 = accumulate(&mut f, &fisher, Average::Ema { decay: 0.9 }, 5, par).unwrap();
            (p, f, [t1, t2, t3])
        };
        let reference = run(Par::Seq);
        for pool in &pools {
            assert!(
                run(Par::Pool(pool)) == reference,
                "n={n}, {} threads",
                pool.current_num_threads()
            );
        }
    }
}

#[test]
fn element_noise_depends_only_on_seed_and_index() {
    // Lengths 1, primes, and sizes off every chunk and SIMD width: a shorter buffer gets exactly
    // the prefix of a longer one.
    let long_n = 3 * fgsf::rng::CHUNK + 1001;
    let fisher: Vec<f32> = (0..long_n).map(|i| (i % 13) as f32).collect();
    let mut long = vec![0f32; long_n];
    scrub(&mut long, &fisher, &ScrubOptions::new(1e-3), 9, Par::Seq).unwrap();
    for n in [0, 1, 2, 3, 7, 31, 4093, 4096, 4097, 8191, long_n] {
        let mut short = vec![0f32; n];
        scrub(
            &mut short,
            &fisher[..n],
            &ScrubOptions::new(1e-3),
            9,
            Par::Seq,
        )
        .unwrap();
        assert_eq!(short[..], long[..n], "n={n}");
    }
    let mut other = vec![0f32; long_n];
    scrub(&mut other, &fisher, &ScrubOptions::new(1e-3), 10, Par::Seq).unwrap();
    assert!(
        other.iter().zip(&long).filter(|(a, b)| a == b).count() < 10,
        "seeds 9 and 10 differ"
    );
}

#[test]
fn zero_lam_leaves_every_bit_alone() {
    let params0 = vec![
        -0.0f32,
        0.0,
        f32::NAN,
        1.5,
        -3.25e-20,
        f32::MIN_POSITIVE / 4.0,
    ];
    let fisher = vec![0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0];
    for opts in [
        ScrubOptions::new(0.0),
        ScrubOptions {
            sigma: 0.0,
            ..ScrubOptions::new(1.0)
        },
    ] {
        let mut params = params0.clone();
        scrub(&mut params, &fisher, &opts, 1, Par::Seq).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&params), bits(&params0));
    }
}

#[test]
fn bad_scalars_are_refused_and_nothing_changes() {
    let fisher = vec![1.0f32; 10];
    let cases: Vec<(ScrubOptions, &str)> = vec![
        (ScrubOptions::new(-1e-7), "lam"),
        (ScrubOptions::new(f64::NAN), "lam"),
        (ScrubOptions::new(f64::INFINITY), "lam"),
        (
            ScrubOptions {
                sigma: -1.0,
                ..ScrubOptions::new(1e-7)
            },
            "sigma",
        ),
        (
            ScrubOptions {
                sigma: f64::NAN,
                ..ScrubOptions::new(1e-7)
            },
            "sigma",
        ),
        (
            ScrubOptions {
                damping: -1e-8,
                ..ScrubOptions::new(1e-7)
            },
            "damping",
        ),
        (
            ScrubOptions {
                damping: f64::INFINITY,
                ..ScrubOptions::new(1e-7)
            },
            "damping",
        ),
        (
            ScrubOptions {
                power: 0.5,
                ..ScrubOptions::new(1e-7)
            },
            "power",
        ),
        (
            ScrubOptions {
                power: f64::NAN,
                ..ScrubOptions::new(1e-7)
            },
            "power",
        ),
        (
            ScrubOptions {
                max_std: Some(0.0),
                ..ScrubOptions::new(1e-7)
            },
            "max_std",
        ),
        (
            ScrubOptions {
                max_std: Some(-1.0),
                ..ScrubOptions::new(1e-7)
            },
            "max_std",
        ),
        (
            ScrubOptions {
                max_std: Some(f64::NAN),
                ..ScrubOptions::new(1e-7)
            },
            "max_std",
        ),
    ];
    for (opts, name) in cases {
        let mut params = vec![0.25f32; 10];
        let err = scrub(&mut params, &fisher, &opts, 0, Par::Seq).unwrap_err();
        assert!(
            matches!(err, KernelError::InvalidScalar { name: n, .. } if n == name),
            "{opts:?}: {err}"
        );
        assert!(err.to_string().starts_with(name));
        assert_eq!(params, vec![0.25f32; 10]);
    }
}

#[test]
fn zero_damping_is_refused_only_where_a_zero_entry_would_get_infinite_noise() {
    let uncapped = ScrubOptions {
        damping: 0.0,
        ..ScrubOptions::new(1e-7)
    };
    let mut params = vec![0f32; 10];
    scrub(&mut params, &[1e-3; 10], &uncapped, 0, Par::Seq).unwrap();
    assert!(params.iter().all(|p| p.is_finite() && *p != 0.0));
    let mut fisher = vec![1e-3f32; 10];
    fisher[7] = 0.0;
    let before = params.clone();
    let err = scrub(&mut params, &fisher, &uncapped, 0, Par::Seq).unwrap_err();
    assert!(
        err.to_string().starts_with("damping must be large enough"),
        "{err}"
    );
    assert_eq!(params, before);
}

#[test]
fn zero_damping_is_fine_with_a_cap() {
    // damping 0 is fine once a cap bounds the noise at zero Fisher.
    let capped = ScrubOptions {
        damping: 0.0,
        max_std: Some(0.1),
        ..ScrubOptions::new(1e-7)
    };
    let mut params = vec![0f32; 10];
    scrub(&mut params, &[0.0; 10], &capped, 0, Par::Seq).unwrap();
    assert!(params.iter().all(|p| p.is_finite() && *p != 0.0));
}

#[test]
fn bad_entries_are_refused_and_nothing_changes() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1e-30] {
        let mut grads = vec![1.0f32; PARALLEL_MIN_LEN + 3];
        grads[PARALLEL_MIN_LEN + 1] = bad;
        let mut params = vec![0.5f32; grads.len()];
        let mut fisher = vec![2.0f32; grads.len()];
        let err = scrub(&mut params, &grads, &ScrubOptions::new(1e-3), 0, Par::Seq).unwrap_err();
        assert!(
            matches!(err, KernelError::InvalidEntry { index, .. } if index == PARALLEL_MIN_LEN + 1),
            "{err}"
        );
        accumulate(&mut fisher, &grads, Average::Mean, 1, Par::Seq).unwrap_err();
        accumulate_scrub(
            &mut params,
            &mut fisher,
            &grads,
            (Average::Mean, 1),
            &ScrubOptions::new(1e-3),
            0,
            Par::Seq,
        )
        .unwrap_err();
        assert!(params.iter().all(|&p| p == 0.5) && fisher.iter().all(|&f| f == 2.0));
    }
}

#[test]
fn bad_lengths_and_decays_are_refused() {
    let mut params = vec![0f32; 3];
    let err = scrub(
        &mut params,
        &[1.0; 4],
        &ScrubOptions::new(1e-3),
        0,
        Par::Seq,
    )
    .unwrap_err();
    assert_eq!(
        err.to_string(),
        "grads_sq has 4 elements but params has 3; they must match"
    );
    let mut fisher = vec![0f32; 3];
    for decay in [1.0, -0.1, f64::NAN] {
        let err =
            accumulate(&mut fisher, &[1.0; 3], Average::Ema { decay }, 1, Par::Seq).unwrap_err();
        assert!(err.to_string().starts_with("decay"));
    }
}

#[test]
fn accumulate_is_a_running_mean_or_an_ema() {
    let batches: Vec<Vec<f32>> = (0..5)
        .map(|b| (0..1000).map(|i| ((i * (b + 3)) % 17) as f32).collect())
        .collect();
    for average in [Average::Mean, Average::Ema { decay: 0.9 }] {
        let mut fisher = vec![123.0f32; 1000]; // the first batch replaces whatever was there
        let mut want = vec![0f64; 1000];
        for (count, g) in batches.iter().enumerate() {
            let trace = accumulate(&mut fisher, g, average, count as u64, Par::Seq).unwrap();
            let w = match (average, count) {
                (_, 0) => 1.0,
                (Average::Mean, c) => 1.0 / (c as f64 + 1.0),
                (Average::Ema { decay }, _) => 1.0 - decay,
            };
            for (x, &gi) in want.iter_mut().zip(g) {
                *x = (1.0 - w) * *x + w * f64::from(gi);
            }
            for (f, x) in fisher.iter().zip(&want) {
                assert!((f64::from(*f) - x).abs() <= 1e-5 * x.abs().max(1.0));
            }
            let sum: f64 = fisher.iter().map(|&f| f64::from(f)).sum();
            assert!((trace - sum).abs() <= 1e-9 * sum.max(1.0));
        }
    }
}

#[test]
fn fused_accumulate_scrub_matches_the_two_calls() {
    let n = PARALLEL_MIN_LEN + 123;
    let g: Vec<f32> = (0..n).map(|i| (i % 7) as f32 * 0.1).collect();
    let opts = ScrubOptions {
        max_std: Some(0.05),
        ..ScrubOptions::new(5e-7)
    };
    let (mut p1, mut f1) = (vec![0.1f32; n], vec![0.3f32; n]);
    let (mut p2, mut f2) = (p1.clone(), f1.clone());
    let t1 = accumulate_scrub(
        &mut p1,
        &mut f1,
        &g,
        (Average::Ema { decay: 0.5 }, 4),
        &opts,
        5,
        Par::Seq,
    )
    .unwrap();
    accumulate(&mut f2, &g, Average::Ema { decay: 0.5 }, 4, Par::Seq).unwrap();
    let t2 = scrub(&mut p2, &f2, &opts, 5, Par::Seq).unwrap();
    assert_eq!((p1, f1), (p2, f2));
    assert!((t1 - t2).abs() <= 1e-12 * t2);
}

#[test]
fn each_row_gets_its_own_scrub_and_a_bad_row_stops_them_all() {
    let (rows, width) = (3, PARALLEL_MIN_LEN + 5); // rows span several chunks
    let grads: Vec<f32> = (0..rows * width).map(|i| (i % 97) as f32 * 0.01).collect();
    let params0: Vec<f32> = (0..rows * width).map(|i| (i % 13) as f32 - 6.0).collect();
    let segments = [width / 3, width];
    let reqs: Vec<Request<'_>> = [(1e-3, 7u64), (0.0, 8), (4e-2, 9)]
        .iter()
        .map(|&(lam, seed)| Request {
            opts: ScrubOptions::new(lam),
            segments: &segments,
            seed,
            stats: true,
        })
        .collect();
    let mut params = params0.clone();
    let all = scrub_rows(Some(&mut params), &grads, &reqs, Par::Seq).unwrap();
    for (k, req) in reqs.iter().enumerate() {
        let row = k * width..(k + 1) * width;
        let mut alone = params0[row.clone()].to_vec();
        let one = scrub_with(Some(&mut alone), &grads[row.clone()], req, Par::Seq).unwrap();
        assert_eq!(one, all[k]);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&alone), bits(&params[row]), "row {k}");
    }
    let mut bad = grads.clone();
    bad[2 * width + 4] = f32::NAN;
    let mut untouched = params0.clone();
    let err = scrub_rows(Some(&mut untouched), &bad, &reqs, Par::Seq).unwrap_err();
    assert!(
        err.to_string()
            .starts_with("row 2: grads_sq must be finite"),
        "{err}"
    );
    assert_eq!(untouched, params0);
}
