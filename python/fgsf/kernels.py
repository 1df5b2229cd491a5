"""Fisher-guided scrubbing on flat float32 buffers: the public kernel API.

CPU tensors and numpy arrays go to the Rust kernel zero-copy; tensors on any other device
(CUDA) go through :func:`scrub_torch_`, a torch implementation of the same formula with the
same arguments and checks. Every check runs before the first write, so an error leaves every
buffer untouched.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypedDict, Union, Unpack, overload

import numpy as np
import torch
from torch.autograd.graph import increment_version

from fgsf import _native

Buffer = Union[torch.Tensor, np.ndarray]

__all__ = [
    "LAWS",
    "Buffer",
    "LawKeywords",
    "ScrubOptions",
    "ScrubStats",
    "as_numpy",
    "batch_weight",
    "check_buffers",
    "check_entries_torch",
    "get_num_threads",
    "get_rng_state",
    "manual_seed",
    "mark_written",
    "resolve_seed",
    "scrub_",
    "scrub_rows_",
    "scrub_rows_torch_",
    "scrub_stats",
    "scrub_torch_",
    "set_num_threads",
    "set_rng_state",
]

_U64 = 1 << 64


def manual_seed(seed: int) -> None:
    """Seeds the package's generator, used by every scrub called with ``seed=None``.

    Each such call takes the next stream of a counter-based generator, so the same seed followed
    by the same calls replays the same noise on any number of threads.
    """
    _native.manual_seed(_as_u64(seed, "seed"))


def get_rng_state() -> tuple[int, int]:
    """The package generator's state ``(key, counter)``, for checkpoints."""
    return _native.get_rng_state()


def set_rng_state(state: tuple[int, int]) -> None:
    """Restores a state returned by :func:`get_rng_state`."""
    key, counter = state
    _native.set_rng_state(_as_u64(key, "state[0]"), _as_u64(counter, "state[1]"))


def set_num_threads(threads: int) -> None:
    """Sets how many threads the Rust kernels use (default: ``RAYON_NUM_THREADS`` or one per core).

    Buffers under 65536 elements always run on the calling thread. When PyTorch trains on the
    same cores, give the kernel as many threads as torch has, not more: the two never run at once.
    """
    _native.set_num_threads(threads)


def get_num_threads() -> int:
    """How many threads the Rust kernels use."""
    return _native.get_num_threads()


def _as_u64(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    return int(value) % _U64


def resolve_seed(seed: int | None) -> int:
    """The noise stream for one call: ``seed`` itself, or the next one of the package generator."""
    return _native.next_seed() if seed is None else _as_u64(seed, "seed")


def _device(x: Buffer) -> torch.device:
    return x.device if isinstance(x, torch.Tensor) else torch.device("cpu")


def _span(x: Buffer) -> tuple[int, int]:
    start = x.data_ptr() if isinstance(x, torch.Tensor) else x.__array_interface__["data"][0]
    return start, start + 4 * _numel(x)


def _numel(x: Buffer) -> int:
    return x.numel() if isinstance(x, torch.Tensor) else x.size


def check_buffers(buffers: dict[str, Buffer], written: tuple[str, ...]) -> torch.device:
    """Checks buffers that a kernel reads (all of them) and writes (``written``).

    Raises ``TypeError`` or ``ValueError`` naming the first bad argument. Returns their device.
    """
    for name, x in buffers.items():
        if not isinstance(x, (torch.Tensor, np.ndarray)):
            raise TypeError(
                f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}"
            )
        expected = torch.float32 if isinstance(x, torch.Tensor) else np.dtype(np.float32)
        if x.dtype != expected:
            raise TypeError(f"{name} must be float32, got {x.dtype}")
        contiguous = x.is_contiguous() if isinstance(x, torch.Tensor) else x.flags.c_contiguous
        if not contiguous:
            raise ValueError(f"{name} must be contiguous")
        if name in written and isinstance(x, np.ndarray) and not x.flags.writeable:
            raise ValueError(f"{name} is read-only; it must be writable")
        if name in written and isinstance(x, torch.Tensor) and x.requires_grad and not x.is_leaf:
            raise ValueError(
                f"{name} was computed by autograd (it requires grad and is no leaf), so writing "
                "it in place would corrupt its graph; pass the parameters' own buffer "
                "(fgsf.flatten_parameters(module).params) instead"
            )
    (first, x0), *rest = buffers.items()
    for name, x in rest:
        if _device(x) != _device(x0):
            raise ValueError(f"{name} is on {_device(x)} but {first} is on {_device(x0)}")
        if _numel(x) != _numel(x0):
            raise ValueError(
                f"{name} has {_numel(x)} elements but {first} has {_numel(x0)}; they must match"
            )
    names = list(buffers)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            (a0, a1), (b0, b1) = _span(buffers[a]), _span(buffers[b])
            if a0 < b1 and b0 < a1 and _numel(buffers[a]) > 0:
                raise ValueError(f"{a} and {b} share memory; they must be separate buffers")
    return _device(x0)


def mark_written(x: Buffer) -> None:
    """After a kernel wrote ``x`` behind torch's back: bumps its autograd version counter, as
    any in-place op does, so that a pending ``backward()`` that saved it (an ``nn.Parameter``
    used since the last backward) raises "modified by an inplace operation" instead of using
    the new values without a word."""
    if isinstance(x, torch.Tensor):
        increment_version(x)


def as_numpy(x: Buffer) -> np.ndarray:
    """A flat numpy view of a checked CPU buffer (no copy)."""
    return x.detach().view(-1).numpy() if isinstance(x, torch.Tensor) else x.reshape(-1)


LAWS = ("absolute", "relative")
_HIST_SHIFT = _native.HIST_SHIFT


@dataclass(frozen=True)
class ScrubStats:
    """What one scrub did, over every weight it touched (``stats=True``, or :func:`scrub_stats`).

    The stds are binned by their float32 bits (16 bins per octave, 4.4% wide), so a quantile is
    exact to that width without a sort.
    """

    trace: float
    """Tr(F) = Σ F_i, in float64."""
    numel: int
    capped: int
    """Weights whose std is the largest the law allows them: ``max_std``, or the floor's std."""
    energy: float
    """Σ std_i²: the expected squared norm of the noise (float64)."""
    histogram: np.ndarray = field(repr=False)
    """Counts of the stds per bin; bin ``b`` starts at the float32 with bits ``b << 19``."""

    @property
    def capped_fraction(self) -> float:
        return self.capped / self.numel if self.numel else math.nan

    def std_quantile(self, q: float) -> float:
        """The ``q``-quantile of the per-weight std: the geometric middle of its bin."""
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"q must be in [0, 1], got {q}")
        if self.numel == 0:
            return math.nan
        cumulative = np.cumsum(self.histogram)
        b = int(np.searchsorted(cumulative, max(1, math.ceil(q * self.numel))))
        edges = (np.array([b, b + 1], dtype=np.uint32) << _HIST_SHIFT).view(np.float32)
        return float(edges[0]) if edges[0] == 0 else float(np.sqrt(edges[0] * np.float64(edges[1])))


class LawKeywords(TypedDict, total=False):
    """The keywords of :class:`ScrubOptions`, as the scrub functions take them."""

    sigma: float
    damping: float
    power: float
    max_std: float | None
    law: str
    floor: float
    samples: float


@dataclass(frozen=True)
class ScrubOptions:
    """The noise law's constants: every scrub function takes them as keywords
    (:class:`LawKeywords`) and reads them through this one record. The defaults are the
    recommended law, the one the harness uses: relative, floor 1e-3, samples 1e7 (chosen in
    ``docs/research/notes.md``); the thesis's formula is ``law="absolute"``, whose strength
    depends on the Fisher's scale and which diverges on a squared-gradient Fisher at the
    thesis's λ (fgsf 0.2.0 and before defaulted to it).

    Fields (each documented below): ``law`` ``"relative"`` or ``"absolute"``; ``sigma`` (the
    strength is (λσ²)^(1/4)); ``power`` (-1/4); ``max_std`` (a cap, or None); ``floor`` and
    ``samples`` (relative law); ``damping`` (absolute law).
    """

    sigma: float = 1.0
    """Uncertainty of the quadratic approximation, >= 0; the strength is (λσ²)^(1/4)."""
    damping: float = 1e-8
    """Absolute law: added to every Fisher entry, >= 0. A zero entry gets the largest noise,
    ``(lam sigma^2)^(1/4) damping^power``."""
    power: float = -0.25
    """Exponent in [-1, 0]; -1/4 is the thesis's, -1/2 what Golatkar's public code does."""
    max_std: float | None = None
    """Cap on the per-weight noise std (> 0), or None."""
    law: str = "relative"
    """``"relative"`` (the default) or ``"absolute"`` (see :func:`scrub_`)."""
    floor: float = 1e-3
    """Relative law: lower bound on ``grads_sq / mean``, >= 0."""
    samples: float = 1e7
    """Relative law: the mean Fisher counts as that of this many samples, > 0."""

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ValueError(f"law must be one of {', '.join(LAWS)}, got {self.law!r}")

    @property
    def relative(self) -> tuple[float, float] | None:
        """``(floor, samples)`` under the relative law, else None (the native kernel reads it)."""
        return (self.floor, self.samples) if self.law == "relative" else None

    def check(self, lam: float) -> None:
        """``ValueError`` naming the first bad value, before any buffer is touched."""
        _native.check_options(lam, self)


def batch_weight(count: int, decay: float | None) -> float:
    """The weight of a new batch in a running average of ``count`` batches: the mean's
    1/(count+1), or the EMA's 1 − decay; the first batch always gets all of it (the Rust
    kernel's ``Average::batch_weight``, for the torch paths and the Kronecker factors)."""
    if count == 0:
        return 1.0
    return 1.0 / (count + 1) if decay is None else 1.0 - decay


def _segment_ends(segments: Sequence[int] | None) -> list[int]:
    if segments is None:
        return []
    ends = [int(e) for e in segments]
    if any(e < 0 for e in ends):
        raise ValueError(f"segments must be non-negative ends, got {ends}")
    return ends


def _stats(trace: float, numel: int, raw: tuple[int, float, np.ndarray] | None) -> ScrubStats:
    assert raw is not None
    capped, energy, histogram = raw
    return ScrubStats(trace, numel, capped, energy, histogram)


@overload
def scrub_(
    params: Buffer,
    grads_sq: Buffer,
    lam: float,
    *,
    segments: Sequence[int] | None = ...,
    seed: int | None = ...,
    stats: Literal[False] = ...,
    **law: Unpack[LawKeywords],
) -> float: ...
@overload
def scrub_(
    params: Buffer,
    grads_sq: Buffer,
    lam: float,
    *,
    segments: Sequence[int] | None = ...,
    seed: int | None = ...,
    stats: Literal[True],
    **law: Unpack[LawKeywords],
) -> ScrubStats: ...
def scrub_(
    params: Buffer,
    grads_sq: Buffer,
    lam: float,
    *,
    segments: Sequence[int] | None = None,
    seed: int | None = None,
    stats: bool = False,
    **law: Unpack[LawKeywords],
) -> float | ScrubStats:
    """Adds Fisher-shaped noise to ``params`` in place.

    ``params += min(c * x**power, max_std) * e`` with ``c = (lam * sigma**2)**0.25`` and
    ``e ~ N(0, I)``, where ``x`` is, by ``law``:

    - ``"relative"`` (the default): ``x = samples * max(grads_sq / mean, floor)``, ``mean`` the
      mean Fisher of the weight's segment (e.g. its layer). The Fisher then only shapes the
      noise: a weight of mean Fisher gets std ``c * samples**power``, one at or below the floor
      ``c * (samples * floor)**power``, whatever the task's Fisher magnitude;
    - ``"absolute"`` (the thesis's formula, Golatkar et al. 2020): ``x = grads_sq + damping``,
      whose noise grows as the Fisher shrinks: at λ 5e-7 on a squared-gradient Fisher it gives
      a median std near 1.4 a weight, enough to swamp a network.

    Args:
        params: float32 weights of any contiguous shape, changed in place (CPU tensor, numpy
            array, or a tensor on another device, which takes the torch path).
        grads_sq: float32 diagonal Fisher (e.g. mean squared per-sample gradients), as many
            elements as ``params``, finite and non-negative.
        lam: forgetting strength >= 0; 0 leaves ``params`` bit-for-bit unchanged.
        **law: the law's constants, ``sigma``, ``damping``, ``power``, ``max_std``, ``law``,
            ``floor``, ``samples``: see :class:`ScrubOptions` for each and its default.
        segments: one past the last element of each segment, the last one ``numel`` (e.g.
            ``FlatParameters.segments()``); None for one segment.
        seed: noise stream; None takes the next one from :func:`manual_seed`'s generator.
        stats: also compute :class:`ScrubStats` of the stds, in the same pass.

    Returns:
        Tr(F) = sum(grads_sq) in float64, or with ``stats`` the :class:`ScrubStats`.

    Raises:
        ValueError, TypeError: naming the bad argument; ``params`` is then untouched. A zero
            Fisher entry with ``damping=0`` (or ``floor=0``) and no ``max_std`` would get infinite
            noise and is refused.
    """
    device = check_buffers({"params": params, "grads_sq": grads_sq}, written=("params",))
    options, ends = ScrubOptions(**law), _segment_ends(segments)
    stream = resolve_seed(seed)
    if device.type != "cpu":  # numpy arrays are always on the CPU: these are tensors
        assert isinstance(params, torch.Tensor) and isinstance(grads_sq, torch.Tensor)
        return scrub_torch_(
            params, grads_sq, lam, segments=segments, seed=stream, stats=stats, **law
        )
    trace, raw = _native.scrub_(
        as_numpy(params), as_numpy(grads_sq), lam, options, ends, stream, stats
    )
    mark_written(params)
    return _stats(trace, _numel(grads_sq), raw) if stats else trace


def scrub_rows_(
    params: Buffer,
    grads_sq: Buffer,
    lam: float | Sequence[float],
    *,
    segments: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    **law: Unpack[LawKeywords],
) -> list[ScrubStats]:
    """:func:`scrub_` on every row of ``[K, P]`` buffers in one call: an ensemble's members.

    Row k is scrubbed with ``lam[k]`` (or ``lam`` for all) and its own noise stream
    ``seeds[k]``, so it gets exactly the noise ``scrub_(params[k], grads_sq[k], lam[k],
    seed=seeds[k], stats=True)`` would add, bit for bit; ``segments`` (of one row) and the
    law's constants are the same for every row. ``seeds`` None takes K streams, in row order,
    from the package generator. Every row is checked before any is written: a bad row is an
    error naming it (``row 2: …``), and then no row is touched.

    Returns:
        Each row's :class:`ScrubStats`.
    """
    for name, x in (("params", params), ("grads_sq", grads_sq)):
        if isinstance(x, (torch.Tensor, np.ndarray)) and x.ndim != 2:
            raise ValueError(
                f"{name} must be [K, P] (one row per member), got shape {tuple(x.shape)}"
            )
    device = check_buffers({"params": params, "grads_sq": grads_sq}, written=("params",))
    rows = params.shape[0]
    if tuple(params.shape) != tuple(grads_sq.shape):
        raise ValueError(
            f"params is {tuple(params.shape)} but grads_sq is {tuple(grads_sq.shape)}; "
            "they must match"
        )
    lams = [float(lam)] * rows if isinstance(lam, (int, float)) else [float(v) for v in lam]
    if len(lams) != rows:
        raise ValueError(f"lam has {len(lams)} entries for {rows} rows; give one per row")
    if seeds is not None and len(seeds) != rows:
        raise ValueError(f"seeds has {len(seeds)} entries for {rows} rows; give one per row")
    options, ends = ScrubOptions(**law), _segment_ends(segments)
    for k, value in enumerate(lams):  # before any stream is taken
        try:
            options.check(value)
        except ValueError as e:
            raise ValueError(f"row {k}: {e}") from None
    given: Sequence[int | None] = [None] * rows if seeds is None else seeds
    streams = [resolve_seed(s) for s in given]
    if device.type != "cpu":
        assert isinstance(params, torch.Tensor) and isinstance(grads_sq, torch.Tensor)
        return scrub_rows_torch_(params, grads_sq, lams, streams, segments=segments, **law)
    out = _native.scrub_rows_(
        as_numpy(params), as_numpy(grads_sq), lams, options, ends, streams, True
    )
    mark_written(params)
    width = params.shape[1]
    return [_stats(trace, width, raw) for trace, raw in out]


def scrub_rows_torch_(
    params: torch.Tensor,
    grads_sq: torch.Tensor,
    lams: Sequence[float],
    seeds: Sequence[int],
    *,
    segments: Sequence[int] | None = None,
    **law: Unpack[LawKeywords],
) -> list[ScrubStats]:
    """:func:`scrub_rows_` in torch (the CUDA path): row k as :func:`scrub_torch_` with
    ``lams[k]`` and ``seeds[k]``; every row's checks run before the first write."""
    for k in range(params.shape[0]):
        try:
            scrub_torch_(None, grads_sq[k], lams[k], segments=segments, **law)
        except ValueError as e:
            raise ValueError(f"row {k}: {e}") from None
    return [
        scrub_torch_(p, g, lam, segments=segments, seed=seed, stats=True, **law)
        for p, g, lam, seed in zip(params, grads_sq, lams, seeds, strict=True)
    ]


def scrub_stats(
    grads_sq: Buffer,
    lam: float,
    *,
    segments: Sequence[int] | None = None,
    **law: Unpack[LawKeywords],
) -> ScrubStats:
    """The :class:`ScrubStats` of the scrub :func:`scrub_` would do with these arguments, without
    doing it: no buffer is written and no noise stream is used."""
    device = check_buffers({"grads_sq": grads_sq}, written=())
    options, ends = ScrubOptions(**law), _segment_ends(segments)
    if device.type != "cpu":
        assert isinstance(grads_sq, torch.Tensor)
        return scrub_torch_(None, grads_sq, lam, segments=segments, stats=True, **law)
    trace, raw = _native.scrub_(None, as_numpy(grads_sq), lam, options, ends, 0, True)
    return _stats(trace, _numel(grads_sq), raw)


def check_entries_torch(name: str, x: torch.Tensor) -> None:
    """The native kernel's entry check (finite, non-negative) for a tensor on any device."""
    bad = ~(torch.isfinite(x) & (x >= 0))
    if bool(bad.any()):
        index = int(bad.view(-1).nonzero()[0, 0])
        value = np.float32(x.view(-1)[index].item())
        raise ValueError(
            f"{name} must be finite and non-negative, got {value} at flat index {index}"
        )


@torch.no_grad()
def scrub_torch_(
    params: torch.Tensor | None,
    grads_sq: torch.Tensor,
    lam: float,
    *,
    segments: Sequence[int] | None = None,
    seed: int = 0,
    stats: bool = False,
    **law: Unpack[LawKeywords],
) -> Any:
    """:func:`scrub_` written in torch, for tensors on any device (the CUDA path); ``params``
    None computes the statistics only, as :func:`scrub_stats`.

    Same formula, arguments, checks and statistics; its noise comes from torch's generator, so
    it agrees with the Rust kernel in distribution, not bit for bit.
    """
    buffers: dict[str, Buffer] = {"grads_sq": grads_sq}
    if params is not None:
        buffers = {"params": params, **buffers}
    check_buffers(buffers, written=("params",))
    options = ScrubOptions(**law)
    options.check(lam)
    sigma, damping, power, max_std = options.sigma, options.damping, options.power, options.max_std
    relative = options.relative
    f = grads_sq.view(-1)
    check_entries_torch("grads_sq", f)
    lengths = _segment_lengths(_segment_ends(segments), f.numel())
    trace = float(f.sum(dtype=torch.float64))
    c = float(np.float32((lam * sigma * sigma) ** 0.25))
    if c == 0.0:
        histogram = np.zeros(2 ** (31 - _HIST_SHIFT), dtype=np.uint64)
        histogram[0] = f.numel()
        return ScrubStats(trace, f.numel(), 0, 0.0, histogram) if stats else trace
    if relative is None:
        zero_x = float(np.float32(damping))
        x = f + zero_x
    else:
        means = (
            torch.stack([s.sum(dtype=torch.float64) / max(1, s.numel()) for s in f.split(lengths)])
            if lengths
            else f.new_zeros(0, dtype=torch.float64)
        )
        floor, samples = relative
        a = torch.where(means > 0, samples / means.clamp(min=1e-300), 0.0).clamp(max=3.4e38).float()
        a = a.repeat_interleave(torch.tensor(lengths, device=f.device))
        zero_x = float(np.float32(samples * floor))
        x = torch.maximum(f * a, torch.tensor(zero_x, device=f.device))
    cap = math.inf if max_std is None else max_std
    std = (c * x.pow(power)).clamp_(max=cap)
    # The largest std the law allows, the same for every element: that of a zero Fisher entry,
    # computed by the same float32 operations so that ``std >= bound`` is exact.
    bound = (c * torch.tensor(zero_x, device=f.device).pow(power)).clamp_(max=cap)
    if max_std is None and not bool(torch.isfinite(std).all()):
        name, value = ("damping", damping) if relative is None else ("floor", options.floor)
        raise ValueError(
            f"{name} must be large enough that the noise std of the smallest Fisher "
            f"entry is finite (or give max_std), got {value}"
        )
    if params is not None:
        gen = torch.Generator(device=params.device).manual_seed(_as_u64(seed, "seed"))
        noise = torch.randn(f.shape, generator=gen, device=f.device, dtype=f.dtype)
        params.view(-1).addcmul_(std, noise)
    if not stats:
        return trace
    bins = torch.bincount(std.view(torch.int32) >> _HIST_SHIFT, minlength=2 ** (31 - _HIST_SHIFT))
    return ScrubStats(
        trace,
        f.numel(),
        int((std >= bound).sum()),
        float((std * std).sum(dtype=torch.float64)),
        bins.cpu().numpy().astype(np.uint64),
    )


def _segment_lengths(ends: list[int], numel: int) -> list[int]:
    """Each segment's length, with the kernel's checks and messages."""
    if not ends:
        return [numel]
    starts = [0, *ends[:-1]]
    for i, (start, end) in enumerate(zip(starts, ends)):
        if end < start:
            raise ValueError(f"segments must not decrease, but entry {i} is {end} after {start}")
    if ends[-1] != numel:
        raise ValueError(f"segments must end at the buffer's length {numel}, got {ends[-1]}")
    return [e - s for s, e in zip(starts, ends)]
