//! The relative noise law and the scrub statistics, against their definitions.
//!
//! Tolerances as in `kernels.rs`: a sample variance of m normal draws is off by more than
//! 5·√(2/m) relative with probability below 1e-6; the seeds are fixed.

use fgsf::{
    accumulate, accumulate_scrub_with, scrub, scrub_with, Average, KernelError, Law, Par, Request,
    ScrubOptions, HIST_BINS, HIST_SHIFT,
};
use rayon::ThreadPoolBuilder;

fn relative(lam: f64, floor: f64, samples: f64) -> ScrubOptions {
    ScrubOptions {
        law: Law::Relative { floor, samples },
        ..ScrubOptions::new(lam)
    }
}

/// A Fisher spread over decades like a critic's, with exact zeros, in segments that do not
/// line up with the 4096-element chunks.
fn layered_fisher() -> (Vec<f32>, Vec<usize>) {
    let ends = vec![3000, 3100, 70_000, 70_256, 140_000];
    let fisher = (0..140_000)
        .map(|i| {
            let layer = ends.iter().position(|&e| i < e).unwrap() as i32;
            if i % 13 == 0 {
                0.0
            } else {
                10f32.powi(layer - 3) * ((i % 97) as f32 / 10.0).powi(3)
            }
        })
        .collect();
    (fisher, ends)
}

/// The relative law's std of every element, in f64 from its definition.
fn expected_stds(fisher: &[f32], ends: &[usize], opts: &ScrubOptions) -> Vec<f64> {
    let Law::Relative { floor, samples } = opts.law else {
        panic!("relative law expected")
    };
    let c = (opts.lam * opts.sigma * opts.sigma).powf(0.25);
    let mut out = Vec::with_capacity(fisher.len());
    let mut start = 0;
    for &end in ends {
        let seg = &fisher[start..end];
        let mean = seg.iter().map(|&f| f64::from(f)).sum::<f64>() / seg.len() as f64;
        for &f in seg {
            let rel = if mean > 0.0 { f64::from(f) / mean } else { 0.0 };
            let s = c * (samples * rel.max(floor)).powf(opts.power);
            out.push(opts.max_std.map_or(s, |m| s.min(m)));
        }
        start = end;
    }
    out
}

#[test]
fn relative_std_follows_its_formula_segment_by_segment() {
    // Every element repeated M times in place, so each has a variance to measure.
    const M: usize = 4000;
    let levels = [0.0f32, 1e-4, 0.01, 1.0, 30.0];
    let ends = [levels.len() * M, 2 * levels.len() * M];
    // Segment 2 is segment 1 times 1e6: the relative law must give it the same noise.
    let fisher: Vec<f32> = (0..ends[1])
        .map(|i| levels[(i / M) % levels.len()] * if i < ends[0] { 1.0 } else { 1e6 })
        .collect();
    let opts = relative(5e-7, 1e-3, 1e6);
    let want = expected_stds(&fisher, &ends, &opts);
    let mut params = vec![0f32; fisher.len()];
    let req = Request {
        segments: &ends,
        ..Request::new(opts, 9)
    };
    scrub_with(Some(&mut params), &fisher, &req, Par::Seq).unwrap();
    for block in 0..2 * levels.len() {
        let xs = &params[block * M..(block + 1) * M];
        let var = xs.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>() / M as f64;
        let s = want[block * M];
        assert!(
            (var / (s * s) - 1.0).abs() < 5.0 * (2.0 / M as f64).sqrt(),
            "block {block}: var {var}, std {s}"
        );
        assert!(
            (s - want[(block % levels.len()) * M]).abs() <= 1e-6 * s,
            "scale-free"
        );
    }
    // The floor: F = 0 and F = 1e-4 (below 1e-3 of the mean) get the same, largest std.
    assert_eq!(want[0], want[M]);
    assert!((want[0] - 0.026_591 * (1e3f64).powf(-0.25)).abs() < 1e-5);
}

#[test]
fn statistics_match_a_direct_computation() {
    let (fisher, ends) = layered_fisher();
    for opts in [
        relative(5e-7, 1e-3, 1e6),
        ScrubOptions {
            max_std: Some(4e-3),
            ..relative(5e-6, 1e-3, 1e6)
        },
        ScrubOptions {
            max_std: Some(1e-3),
            ..ScrubOptions::new(5e-7)
        },
    ] {
        let stds = match opts.law {
            Law::Relative { .. } => expected_stds(&fisher, &ends, &opts),
            Law::Absolute => fisher
                .iter()
                .map(|&f| {
                    let s = 0.026_591_479 * (f64::from(f) + 1e-8).powf(-0.25);
                    s.min(1e-3)
                })
                .collect(),
        };
        let req = Request {
            segments: &ends,
            stats: true,
            ..Request::new(opts, 3)
        };
        let got = scrub_with(None, &fisher, &req, Par::Seq).unwrap();
        let stats = got.stats.unwrap();
        let energy: f64 = stds.iter().map(|s| s * s).sum();
        assert!((stats.energy / energy - 1.0).abs() < 1e-5, "{opts:?}");
        let largest = stds.iter().copied().fold(0.0, f64::max);
        let capped = stds
            .iter()
            .filter(|&&s| s >= largest * (1.0 - 1e-6))
            .count() as u64;
        assert_eq!(stats.capped, capped, "{opts:?}");
        assert_eq!(stats.histogram.len(), HIST_BINS);
        assert_eq!(stats.histogram.iter().sum::<u64>(), fisher.len() as u64);
        // Each std lands in the bin its f32 bits name.
        let mut direct = vec![0u64; HIST_BINS];
        for &s in &stds {
            direct[((s as f32).to_bits() >> HIST_SHIFT) as usize] += 1;
        }
        let moved: u64 = direct
            .iter()
            .zip(&stats.histogram)
            .map(|(a, b)| a.abs_diff(*b))
            .sum();
        assert!(
            moved <= 2 * fisher.len() as u64 / 1000,
            "{moved} off their bin"
        );
        let sum: f64 = fisher.iter().map(|&f| f64::from(f)).sum();
        assert!((got.trace - sum).abs() <= 1e-9 * sum);
    }
}

#[test]
fn statistics_and_segments_change_no_bit_of_the_noise_or_its_threads() {
    let (fisher, ends) = layered_fisher();
    let pool = ThreadPoolBuilder::new().num_threads(3).build().unwrap();
    let opts = relative(5e-7, 1e-3, 1e6);
    let run = |stats: bool, par: Par<'_>| {
        let mut params = vec![0.5f32; fisher.len()];
        let req = Request {
            segments: &ends,
            stats,
            ..Request::new(opts, 17)
        };
        let out = scrub_with(Some(&mut params), &fisher, &req, par).unwrap();
        (params, out)
    };
    let (plain, _) = run(false, Par::Seq);
    let (with_stats, seq) = run(true, Par::Seq);
    let (threaded, par) = run(true, Par::Pool(&pool));
    assert_eq!(plain, with_stats);
    assert_eq!(plain, threaded);
    assert_eq!(seq, par);
    // One segment under the absolute law is the plain scrub, bit for bit.
    let abs = ScrubOptions::new(5e-7);
    let mut a = vec![0.5f32; fisher.len()];
    let mut b = a.clone();
    scrub(&mut a, &fisher, &abs, 4, Par::Seq).unwrap();
    let req = Request {
        stats: true,
        ..Request::new(abs, 4)
    };
    scrub_with(Some(&mut b), &fisher, &req, Par::Pool(&pool)).unwrap();
    assert_eq!(a, b);
}

#[test]
fn an_all_zero_segment_sits_at_the_floor() {
    let fisher: Vec<f32> = (0..200).map(|i| if i < 100 { 0.0 } else { 2.0 }).collect();
    let req = Request {
        segments: &[100, 200],
        stats: true,
        ..Request::new(relative(1e-4, 1e-2, 100.0), 0)
    };
    let stats = scrub_with(None, &fisher, &req, Par::Seq)
        .unwrap()
        .stats
        .unwrap();
    let c = (1e-4f64).powf(0.25);
    let floor_std = c * (100.0f64 * 1e-2).powf(-0.25);
    let mean_std = c * 100.0f64.powf(-0.25);
    let want = 100.0 * floor_std.powi(2) + 100.0 * mean_std.powi(2);
    assert!((stats.energy / want - 1.0).abs() < 1e-6);
    assert_eq!(stats.capped, 100);
}

#[test]
fn bad_segments_and_floors_are_refused_and_nothing_changes() {
    let fisher = vec![0.0f32; 10];
    let cases: Vec<(ScrubOptions, Vec<usize>, &str)> = vec![
        (
            relative(1e-3, 1e-3, 1e6),
            vec![4, 3, 10],
            "segments must not decrease",
        ),
        (
            relative(1e-3, 1e-3, 1e6),
            vec![4, 9],
            "segments must end at the buffer's length 10",
        ),
        (
            relative(1e-3, -1.0, 1e6),
            vec![],
            "floor must be finite and >= 0",
        ),
        (relative(1e-3, f64::NAN, 1e6), vec![], "floor must be"),
        (
            relative(1e-3, 1e-3, 0.0),
            vec![],
            "samples must be finite, > 0",
        ),
        (
            relative(1e-3, 1e-3, f64::INFINITY),
            vec![],
            "samples must be finite, > 0",
        ),
        (
            relative(1e-3, 0.0, 1e6),
            vec![],
            "floor must be large enough",
        ),
    ];
    for (opts, segments, message) in cases {
        let mut params = vec![0.25f32; 10];
        let req = Request {
            segments: &segments,
            stats: true,
            ..Request::new(opts, 0)
        };
        let err = scrub_with(Some(&mut params), &fisher, &req, Par::Seq).unwrap_err();
        assert!(err.to_string().starts_with(message), "{err}");
        assert!(matches!(
            err,
            KernelError::InvalidScalar { .. } | KernelError::InvalidSegments { .. }
        ));
        assert_eq!(params, vec![0.25f32; 10]);
    }
    // A zero floor is fine where no entry is zero, or where a cap bounds the noise.
    let mut params = vec![0f32; 10];
    scrub_with(
        Some(&mut params),
        &[1.0; 10],
        &Request::new(relative(1e-3, 0.0, 1e6), 0),
        Par::Seq,
    )
    .unwrap();
    let capped = ScrubOptions {
        max_std: Some(0.1),
        ..relative(1e-3, 0.0, 1e6)
    };
    scrub_with(
        Some(&mut params),
        &fisher,
        &Request::new(capped, 0),
        Par::Seq,
    )
    .unwrap();
    assert!(params.iter().all(|p| p.is_finite() && *p != 0.0));
}

#[test]
fn fused_accumulate_scrub_uses_the_updated_fishers_segment_means() {
    let (g, ends) = layered_fisher();
    let opts = relative(5e-7, 1e-3, 1e6);
    let req = Request {
        segments: &ends,
        stats: true,
        ..Request::new(opts, 8)
    };
    let (mut p1, mut f1) = (vec![0.1f32; g.len()], vec![0.3f32; g.len()]);
    let (mut p2, mut f2) = (p1.clone(), f1.clone());
    let avg = Average::Ema { decay: 0.5 };
    let fused = accumulate_scrub_with(&mut p1, &mut f1, &g, (avg, 4), &req, Par::Seq).unwrap();
    accumulate(&mut f2, &g, avg, 4, Par::Seq).unwrap();
    let apart = scrub_with(Some(&mut p2), &f2, &req, Par::Seq).unwrap();
    assert_eq!((p1, f1), (p2, f2));
    assert_eq!(fused.stats, apart.stats);
    assert!((fused.trace - apart.trace).abs() <= 1e-12 * apart.trace);
}
