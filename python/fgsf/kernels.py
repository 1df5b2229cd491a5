"""Fisher-guided scrubbing on flat float32 buffers: the public kernel API.

CPU tensors and numpy arrays go to the Rust kernel zero-copy; tensors on any other device
(CUDA) go through :func:`scrub_torch_`, a torch implementation of the same formula with the
same arguments and checks. Every check runs before the first write, so an error leaves every
buffer untouched.
"""

from __future__ import annotations

from typing import Union

import numpy as np
import torch

from fgsf import _native

Buffer = Union[torch.Tensor, np.ndarray]

__all__ = [
    "Buffer",
    "as_numpy",
    "check_buffers",
    "check_entries_torch",
    "get_num_threads",
    "get_rng_state",
    "manual_seed",
    "resolve_seed",
    "scrub_",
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
            raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
        expected = torch.float32 if isinstance(x, torch.Tensor) else np.dtype(np.float32)
        if x.dtype != expected:
            raise TypeError(f"{name} must be float32, got {x.dtype}")
        contiguous = x.is_contiguous() if isinstance(x, torch.Tensor) else x.flags.c_contiguous
        if not contiguous:
            raise ValueError(f"{name} must be contiguous")
        if name in written and isinstance(x, np.ndarray) and not x.flags.writeable:
            raise ValueError(f"{name} is read-only; it must be writable")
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


def as_numpy(x: Buffer) -> np.ndarray:
    """A flat numpy view of a checked CPU buffer (no copy)."""
    return x.detach().view(-1).numpy() if isinstance(x, torch.Tensor) else x.reshape(-1)


def scrub_(
    params: Buffer,
    grads_sq: Buffer,
    lam: float,
    *,
    sigma: float = 1.0,
    damping: float = 1e-8,
    power: float = -0.25,
    max_std: float | None = None,
    seed: int | None = None,
) -> float:
    """Adds Fisher-shaped noise to ``params`` in place.

    ``params += min((lam * sigma**2)**0.25 * (grads_sq + damping)**power, max_std) * e`` with
    ``e ~ N(0, I)``: the thesis's FGSF step (power -1/4, from Golatkar et al. 2020); power -1/2
    is what Golatkar's public code does.

    Args:
        params: float32 weights of any contiguous shape, changed in place (CPU tensor, numpy
            array, or a tensor on another device, which takes the torch path).
        grads_sq: float32 diagonal Fisher (e.g. mean squared per-sample gradients), as many
            elements as ``params``, finite and non-negative.
        lam: forgetting strength >= 0; 0 leaves ``params`` bit-for-bit unchanged.
        sigma: uncertainty of the quadratic approximation, >= 0.
        damping: added to every Fisher entry, >= 0. Parameters with zero Fisher get the
            largest noise, ``(lam sigma^2)^(1/4) damping^power``.
        power: exponent in [-1, 0].
        max_std: cap on the per-weight noise std (> 0), or None.
        seed: noise stream; None takes the next one from :func:`manual_seed`'s generator.

    Returns:
        Tr(F) = sum(grads_sq), computed in float64.
    """
    device = check_buffers({"params": params, "grads_sq": grads_sq}, written=("params",))
    stream = resolve_seed(seed)
    if device.type != "cpu":  # numpy arrays are always on the CPU: these are tensors
        assert isinstance(params, torch.Tensor) and isinstance(grads_sq, torch.Tensor)
        return scrub_torch_(params, grads_sq, lam, sigma=sigma, damping=damping, power=power,
                            max_std=max_std, seed=stream)
    return _native.scrub_(as_numpy(params), as_numpy(grads_sq), lam, sigma, damping, power,
                          max_std, stream)


def check_entries_torch(name: str, x: torch.Tensor) -> None:
    """The native kernel's entry check (finite, non-negative) for a tensor on any device."""
    bad = ~(torch.isfinite(x) & (x >= 0))
    if bool(bad.any()):
        index = int(bad.view(-1).nonzero()[0, 0])
        value = np.float32(x.view(-1)[index].item())
        raise ValueError(f"{name} must be finite and non-negative, got {value} at flat index {index}")


@torch.no_grad()
def scrub_torch_(
    params: torch.Tensor,
    grads_sq: torch.Tensor,
    lam: float,
    *,
    sigma: float = 1.0,
    damping: float = 1e-8,
    power: float = -0.25,
    max_std: float | None = None,
    seed: int = 0,
) -> float:
    """:func:`scrub_` written in torch, for tensors on any device (the CUDA path).

    Same formula, arguments and checks; its noise comes from torch's generator, so it agrees
    with the Rust kernel in distribution, not bit for bit.
    """
    check_buffers({"params": params, "grads_sq": grads_sq}, written=("params",))
    _native.check_options(lam, sigma, damping, power, max_std)
    f = grads_sq.view(-1)
    check_entries_torch("grads_sq", f)
    trace = float(f.sum(dtype=torch.float64))
    c = (lam * sigma * sigma) ** 0.25
    if c == 0.0:
        return trace
    gen = torch.Generator(device=params.device).manual_seed(_as_u64(seed, "seed"))
    noise = torch.randn(f.shape, generator=gen, device=f.device, dtype=f.dtype)
    std = (f + damping).pow_(power).mul_(c)
    if max_std is not None:
        std.clamp_(max=max_std)
    params.view(-1).addcmul_(std, noise)
    return trace
