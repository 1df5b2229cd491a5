//! Branch-free f32 approximations that vectorise, for the noise kernels.
//!
//! Every multiply-add is an explicit `mul_add`: one fused instruction where the kernels are
//! built with FMA, and the correctly rounded `fmaf` elsewhere, so every build gives the same
//! bits (the portable build is just slower).
//!
//! `sin` and `cos` use the Cephes polynomials (about one ulp), `ln` a shorter fit of its own.

/// Natural log for finite positive normal `x`, branch-free.
///
/// `x = 2^e · m` with `m` in [√½, √2), then `ln(1+t) = t − t²/2 + t³·P(t)` with `t = m − 1` and
/// a degree-5 `P` fitted by least squares on Chebyshev nodes (worst error 1e-7, the f32 level;
/// Cephes `logf` reaches the same with degree 8).
#[inline(always)]
pub fn ln(x: f32) -> f32 {
    const SQRT_HALF: f32 = std::f32::consts::FRAC_1_SQRT_2;
    const P: [f32; 6] = [
        0.333_347_6,
        -0.249_798_82,
        0.199_103_46,
        -0.171_799_33,
        0.161_327_17,
        -0.101_573_78,
    ];
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f00_0000); // in [0.5, 1)
    let small = m < SQRT_HALF;
    e -= i32::from(small);
    m = if small { m + m } else { m };
    let t = m - 1.0;
    let mut p = P[5];
    for &c in P[..5].iter().rev() {
        p = p.mul_add(t, c);
    }
    let t2 = t * t;
    let poly = (t2 * t).mul_add(p, (-0.5f32).mul_add(t2, t));
    (e as f32).mul_add(std::f32::consts::LN_2, poly)
}

/// `(sin φ, cos φ)` for |φ| ≤ π/4 (Cephes `sinf`/`cosf` kernels).
#[inline(always)]
pub fn sincos_quarter(phi: f32) -> (f32, f32) {
    let z = phi * phi;
    let s = (-1.951_529_6e-4f32)
        .mul_add(z, 8.332_161e-3)
        .mul_add(z, -1.666_665_5e-1);
    let c = 2.443_315_7e-5f32
        .mul_add(z, -1.388_731_6e-3)
        .mul_add(z, 4.166_664_6e-2);
    (
        (s * z).mul_add(phi, phi),
        (c * z).mul_add(z, (-0.5f32).mul_add(z, 1.0)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_matches_std_to_a_few_ulp() {
        for i in 1..=100_000u32 {
            let u = i as f32 / 100_000.0;
            let (got, want) = (ln(u), u.ln());
            assert!(
                (got - want).abs() <= 2e-7 * want.abs().max(1.0),
                "ln({u}) = {got}, want {want}"
            );
        }
        assert_eq!(ln(1.0), 0.0);
    }

    #[test]
    fn sincos_matches_std_on_its_range() {
        for i in -1000..=1000 {
            let phi = i as f32 / 1000.0 * std::f32::consts::FRAC_PI_4;
            let (s, c) = sincos_quarter(phi);
            assert!((s - phi.sin()).abs() < 2e-7, "sin({phi})");
            assert!((c - phi.cos()).abs() < 2e-7, "cos({phi})");
        }
    }
}
