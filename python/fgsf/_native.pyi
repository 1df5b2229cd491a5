"""Type stubs for the Rust extension module (checked with ``python -m mypy.stubtest``)."""

from typing import Protocol

import numpy as np
import numpy.typing as npt

__all__ = [
    "BUILD_COMMIT",
    "BUILD_DIRTY",
    "CHUNK",
    "HIST_SHIFT",
    "accumulate_",
    "accumulate_scrub_",
    "check_decay",
    "check_options",
    "get_num_threads",
    "get_rng_state",
    "kfac_root",
    "kfac_scrub_",
    "manual_seed",
    "next_seed",
    "scrub_",
    "scrub_rows_",
    "set_num_threads",
    "set_rng_state",
    "simd_backend",
]

BUILD_COMMIT: str | None
BUILD_DIRTY: bool | None
CHUNK: int
HIST_SHIFT: int

_Stats = tuple[int, float, npt.NDArray[np.uint64]] | None

class _Law(Protocol):
    """The law's parameters but λ, read by attribute (``fgsf.kernels.ScrubOptions``)."""

    @property
    def sigma(self) -> float: ...
    @property
    def damping(self) -> float: ...
    @property
    def power(self) -> float: ...
    @property
    def max_std(self) -> float | None: ...
    @property
    def relative(self) -> tuple[float, float] | None: ...

def scrub_(
    params: npt.NDArray[np.float32] | None,
    grads_sq: npt.NDArray[np.float32],
    lam: float,
    law: _Law,
    segments: list[int],
    seed: int,
    stats: bool,
) -> tuple[float, _Stats]: ...
def scrub_rows_(
    params: npt.NDArray[np.float32] | None,
    grads_sq: npt.NDArray[np.float32],
    lams: list[float],
    law: _Law,
    segments: list[int],
    seeds: list[int],
    stats: bool,
) -> list[tuple[float, _Stats]]: ...
def accumulate_(
    fisher: npt.NDArray[np.float32],
    grads_sq: npt.NDArray[np.float32],
    count: int,
    decay: float | None,
) -> float: ...
def accumulate_scrub_(
    params: npt.NDArray[np.float32],
    fisher: npt.NDArray[np.float32],
    grads_sq: npt.NDArray[np.float32],
    count: int,
    decay: float | None,
    lam: float,
    law: _Law,
    segments: list[int],
    seed: int,
    stats: bool,
) -> tuple[float, _Stats]: ...
def kfac_root(
    factor: npt.NDArray[np.float64], damping: float, cap: float | None = None, floor: float = 0.0
) -> npt.NDArray[np.float64]: ...
def kfac_scrub_(
    params: npt.NDArray[np.float32],
    weight: int,
    bias: int | None,
    rows: int,
    cols: int,
    root_g: npt.NDArray[np.float32],
    root_a: npt.NDArray[np.float32],
    scale: float,
    seed: int,
) -> None: ...
def check_options(lam: float, law: _Law) -> None: ...
def check_decay(decay: float | None) -> None: ...
def manual_seed(seed: int) -> None: ...
def next_seed() -> int: ...
def get_rng_state() -> tuple[int, int]: ...
def set_rng_state(key: int, counter: int) -> None: ...
def set_num_threads(threads: int) -> None: ...
def get_num_threads() -> int: ...
def simd_backend() -> str: ...
