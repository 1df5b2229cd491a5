//! Counter-keyed Gaussian noise in fixed-size chunks.
//!
//! The noise for element `i` of a buffer depends only on `(seed, i)`: the buffer is cut into
//! chunks of [`CHUNK`] elements, chunk `k` seeds its own generator from `hash(seed, k)`, and each
//! chunk is filled sequentially. Threads take whole chunks, so the result is bit-identical for any
//! number of threads.
//!
//! Inside a chunk, [`LANES`] independent xoshiro128+ generators (Blackman & Vigna 2018) run side
//! by side in struct-of-arrays form, which the compiler turns into SIMD; each lane's state comes
//! from SplitMix64 of the chunk key. xoshiro128+ has a 2^128 − 1 period and passes BigCrush
//! except for linearity in its lowest bits; only the top 24 bits of each output are used, as its
//! authors recommend for floating point. A chunk draws 4096 / 16 = 256 outputs per lane, so
//! overlap between lanes or chunks is out of the question. Pairs of uniforms become normals by
//! Box–Muller, with the branch-free polynomials of [`crate::fastmath`] so the whole pass
//! vectorises.

/// Elements per independently seeded chunk. Part of the noise stream's definition: changing it
/// changes every draw.
pub const CHUNK: usize = 4096;

/// Generators run side by side inside one chunk.
pub const LANES: usize = 16;

/// SplitMix64's output function (Steele, Lea & Flood 2014): a bijective 64-bit mixer.
#[must_use]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

const GOLDEN_GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// Key of chunk `chunk` in the stream `seed`.
#[must_use]
pub fn chunk_key(seed: u64, chunk: u64) -> u64 {
    mix64(mix64(seed.wrapping_add(GOLDEN_GAMMA)) ^ chunk.wrapping_mul(GOLDEN_GAMMA))
}

/// [`LANES`] xoshiro128+ generators in struct-of-arrays form.
struct Lanes {
    s: [[u32; LANES]; 4],
}

impl Lanes {
    fn new(key: u64) -> Self {
        let mut s = [[0u32; LANES]; 4];
        let mut z = key;
        for lane in 0..LANES {
            for word in 0..2 {
                z = z.wrapping_add(GOLDEN_GAMMA);
                let bits = mix64(z);
                s[2 * word][lane] = bits as u32;
                s[2 * word + 1][lane] = (bits >> 32) as u32;
            }
            // The all-zero state is xoshiro's one fixed point; SplitMix64 reaches it with
            // probability 2^-128, but a generator must never be stuck.
            if (0..4).all(|w| s[w][lane] == 0) {
                s[0][lane] = 1;
            }
        }
        Self { s }
    }

    #[inline(always)]
    fn next(&mut self) -> [u32; LANES] {
        let [s0, s1, s2, s3] = &mut self.s;
        let mut out = [0u32; LANES];
        for l in 0..LANES {
            out[l] = s0[l].wrapping_add(s3[l]);
            let t = s1[l] << 9;
            s2[l] ^= s0[l];
            s3[l] ^= s1[l];
            s1[l] ^= s2[l];
            s0[l] ^= s3[l];
            s2[l] ^= t;
            s3[l] = s3[l].rotate_left(11);
        }
        out
    }
}

/// Fills `buf` with the bits of [`CHUNK`] standard normal f32s (`f32::from_bits`) from the
/// chunk generator keyed by `key`.
///
/// Two plain passes the compiler vectorises, in one buffer: raw bits from the lanes, then
/// Box–Muller in place, pairing word `j` of the first half with word `j` of the second.
#[inline(always)]
pub fn fill_normal(key: u64, buf: &mut [u32; CHUNK]) {
    let mut lanes = Lanes::new(key);
    for step in buf.chunks_exact_mut(LANES) {
        step.copy_from_slice(&lanes.next());
    }
    let (first, second) = buf.split_at_mut(CHUNK / 2);
    for (a, b) in first.iter_mut().zip(second) {
        let (x, y) = box_muller(*a, *b);
        (*a, *b) = (x.to_bits(), y.to_bits());
    }
}

/// Two independent standard normals from two words of random bits.
#[inline(always)]
fn box_muller(a: u32, b: u32) -> (f32, f32) {
    const TWO_POW_M24: f32 = 1.0 / 16_777_216.0;
    const TWO_POW_M22: f32 = 1.0 / 4_194_304.0;
    // u in (0, 1], so ln(u) is finite; r = sqrt(-2 ln u). The shifted words fit in i32, which
    // converts to f32 in one SIMD instruction where u32 does not.
    let u = ((a >> 8) + 1) as i32 as f32 * TWO_POW_M24;
    let r = (-2.0 * ln(u)).sqrt();
    // The angle is uniform on the circle: 2 bits pick a quarter turn, 22 bits an angle in
    // [-π/4, π/4) within it, so the polynomials never leave their accurate range.
    let v = ((b >> 8) & 0x003f_ffff) as i32 as f32 * TWO_POW_M22;
    let (s, c) = sincos_quarter((v - 0.5) * std::f32::consts::FRAC_PI_2);
    let (mut x, mut y) = (r * c, r * s);
    if b & (1 << 30) != 0 {
        (x, y) = (-y, x);
    }
    if b & (1 << 31) != 0 {
        (x, y) = (-x, -y);
    }
    (x, y)
}

use crate::fastmath::{ln, sincos_quarter};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_key_same_noise_other_key_other_noise() {
        let (mut a, mut b, mut c) = ([0u32; CHUNK], [0u32; CHUNK], [0u32; CHUNK]);
        fill_normal(7, &mut a);
        fill_normal(7, &mut b);
        fill_normal(chunk_key(7, 1), &mut c);
        assert_eq!(a, b);
        assert!(a.iter().zip(&c).all(|(x, y)| x != y));
        assert!(a.iter().all(|&x| f32::from_bits(x).is_finite()));
    }
}
