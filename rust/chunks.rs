//! Running a per-chunk kernel over aligned buffers, on one thread or a rayon pool, with results
//! that do not depend on which.
//!
//! Buffers are split only at multiples of [`CHUNK`], each chunk knows its global index (which
//! keys its noise), and per-chunk partial sums are added in chunk order at the end, so the
//! floating-point result is the same bits for any number of threads.

use crate::rng::CHUNK;
use rayon::ThreadPool;

/// Buffers shorter than this stay on the calling thread: below it, handing work to a second
/// thread costs more than it saves.
pub const PARALLEL_MIN_LEN: usize = 1 << 16;

/// Where a kernel may run.
#[derive(Clone, Copy)]
pub enum Par<'a> {
    /// On the calling thread.
    Seq,
    /// On this pool, when the buffer is long enough to be worth it.
    Pool(&'a ThreadPool),
}

/// A set of equally long buffers that can be cut in two at the same place.
pub trait Buffers: Sized + Send {
    fn len(&self) -> usize;
    fn split(self, mid: usize) -> (Self, Self);
}

impl Buffers for &[f32] {
    fn len(&self) -> usize {
        <[f32]>::len(self)
    }
    fn split(self, mid: usize) -> (Self, Self) {
        self.split_at(mid)
    }
}

impl Buffers for &mut [f32] {
    fn len(&self) -> usize {
        <[f32]>::len(self)
    }
    fn split(self, mid: usize) -> (Self, Self) {
        self.split_at_mut(mid)
    }
}

/// A bare length, for passes that index buffers themselves: chunks of it are their lengths.
impl Buffers for usize {
    fn len(&self) -> usize {
        *self
    }
    fn split(self, mid: usize) -> (Self, Self) {
        (mid, self - mid)
    }
}

impl<A: Buffers, B: Buffers> Buffers for (A, B) {
    fn len(&self) -> usize {
        self.0.len()
    }
    fn split(self, mid: usize) -> (Self, Self) {
        let (a0, a1) = self.0.split(mid);
        let (b0, b1) = self.1.split(mid);
        ((a0, b0), (a1, b1))
    }
}

impl<A: Buffers, B: Buffers, C: Buffers> Buffers for (A, B, C) {
    fn len(&self) -> usize {
        self.0.len()
    }
    fn split(self, mid: usize) -> (Self, Self) {
        let (a0, a1) = self.0.split(mid);
        let (b0, b1) = self.1.split(mid);
        let (c0, c1) = self.2.split(mid);
        ((a0, b0, c0), (a1, b1, c1))
    }
}

/// Calls `kernel(chunk_index, chunk)` on every [`CHUNK`]-sized piece of `bufs` (the last one may
/// be shorter) and returns the sum of its results, added in chunk order.
pub fn sum_over_chunks<B, F>(bufs: B, par: Par<'_>, kernel: F) -> f64
where
    B: Buffers,
    F: Fn(usize, B) -> f64 + Sync,
{
    map_chunks(bufs, par, kernel).iter().sum()
}

/// Calls `kernel(chunk_index, chunk)` on every [`CHUNK`]-sized piece of `bufs` (the last one may
/// be shorter) and returns its results in chunk order, whichever thread computed them.
pub fn map_chunks<B, T, F>(bufs: B, par: Par<'_>, kernel: F) -> Vec<T>
where
    B: Buffers,
    T: Default + Send,
    F: Fn(usize, B) -> T + Sync,
{
    let mut parts: Vec<T> = std::iter::repeat_with(T::default)
        .take(bufs.len().div_ceil(CHUNK))
        .collect();
    match par {
        Par::Pool(pool) if bufs.len() >= PARALLEL_MIN_LEN && pool.current_num_threads() > 1 => {
            pool.install(|| split_and_run(bufs, 0, &mut parts, &kernel, true));
        }
        _ => split_and_run(bufs, 0, &mut parts, &kernel, false),
    }
    parts
}

fn split_and_run<B, T, F>(bufs: B, first: usize, parts: &mut [T], kernel: &F, parallel: bool)
where
    B: Buffers,
    T: Send,
    F: Fn(usize, B) -> T + Sync,
{
    // Halve down to pieces of a few chunks; rayon's work stealing balances the rest.
    const LEAF_CHUNKS: usize = 4;
    if parallel && parts.len() > LEAF_CHUNKS {
        let half = parts.len() / 2;
        let (left, right) = bufs.split(half * CHUNK);
        let (p_left, p_right) = parts.split_at_mut(half);
        rayon::join(
            || split_and_run(left, first, p_left, kernel, true),
            || split_and_run(right, first + half, p_right, kernel, true),
        );
        return;
    }
    let mut rest = bufs;
    for (i, part) in parts.iter_mut().enumerate() {
        let take = CHUNK.min(rest.len());
        let (chunk, tail) = rest.split(take);
        *part = kernel(first + i, chunk);
        rest = tail;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_element_is_visited_once_with_its_chunk_index() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for n in [
            0,
            1,
            CHUNK - 1,
            CHUNK,
            CHUNK + 1,
            PARALLEL_MIN_LEN + 17 * CHUNK + 3,
        ] {
            let mut seen = vec![0f32; n];
            let total = sum_over_chunks(seen.as_mut_slice(), Par::Pool(&pool), |k, chunk| {
                for x in chunk.iter_mut() {
                    *x += 1.0 + k as f32;
                }
                chunk.len() as f64
            });
            assert_eq!(total, n as f64);
            for (i, x) in seen.iter().enumerate() {
                assert_eq!(*x, 1.0 + (i / CHUNK) as f32, "n={n}, i={i}");
            }
        }
    }
}
