//! fgsf: Fisher-guided selective forgetting for deep reinforcement learning.
//!
//! Plain kernels on `f32` slices ([`scrub`], [`scrub_with`], [`scrub_rows`], [`accumulate`], [`accumulate_scrub`],
//! [`check_entries`], [`fisher_trace`]), the Kronecker-factored [`inverse_fourth_root`] and
//! [`kron_scrub`], that never see a Python type, and, behind the `python` feature, the thin
//! PyO3 module `fgsf._native` that wraps them.

mod chunks;
mod error;
mod fastmath;
mod kfac;
mod law;
pub mod rng;
mod scrub;

#[cfg(feature = "python")]
mod bindings;

pub use chunks::{Par, PARALLEL_MIN_LEN};
pub use error::KernelError;
pub use kfac::{inverse_fourth_root, kron_scrub, LinearSlice};
pub use law::{Law, NoiseScale, ScrubOptions};
pub use scrub::{
    accumulate, accumulate_scrub, accumulate_scrub_with, check_entries, fisher_trace, scrub,
    scrub_rows, scrub_with, Average, Request, ScrubStats, Scrubbed, HIST_BINS, HIST_SHIFT,
};
