"""fgsf: Fisher-guided selective forgetting against the primacy bias in deep RL.

The kernel API (all a training loop needs): :class:`Scrubber` (FGSF in three lines),
:func:`scrub_`, :class:`ScrubOptions`, :class:`DiagonalFisher`, :class:`KroneckerFisher`,
:func:`flatten_parameters`, and the generator and thread controls; it needs numpy and torch
only. Above it, in one import
direction: :mod:`fgsf.rl` (the SAC harness, ``fgsf[rl]``), :mod:`fgsf.study` (grids of runs,
their tables and figures, ``fgsf[study]``) and :mod:`fgsf.cli` (the ``fgsf`` command).
"""

from fgsf.diagonal import DiagonalFisher
from fgsf.flat import FlatParameters, flatten_parameters
from fgsf.kernels import (
    ScrubOptions,
    ScrubStats,
    get_num_threads,
    get_rng_state,
    manual_seed,
    scrub_,
    scrub_rows_,
    scrub_stats,
    set_num_threads,
    set_rng_state,
)
from fgsf.kronecker import KroneckerFisher
from fgsf.scrubber import Scrubber

__version__ = "0.3.0"

__all__ = [
    "DiagonalFisher",
    "FlatParameters",
    "KroneckerFisher",
    "ScrubOptions",
    "ScrubStats",
    "Scrubber",
    "__version__",
    "flatten_parameters",
    "get_num_threads",
    "get_rng_state",
    "manual_seed",
    "scrub_",
    "scrub_rows_",
    "scrub_stats",
    "set_num_threads",
    "set_rng_state",
]
