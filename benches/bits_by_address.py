"""Which operations on a member's path give other bits for the same numbers at another address,
thread count, batch size or pack size, on this CPU.

Three tables:

1. **Address and threads.** Each operation runs on the same inputs with its weights (or the
   tensor it steps) copied to 16 addresses (offsets of 0..15 float32 elements from a 64-byte
   boundary), at one and two torch threads, and the table counts the distinct results. The
   layout of fgsf.rl.networks puts every member's weights at a single run's address modulo 64,
   so an operation that depends on the address alone does not change a member's numbers; one
   that depends on the thread count does, for runs at more than one thread.
2. **Batch size.** The layer's product (``F.linear``, as a member's modules compute acting,
   evaluation, the TD target and the Fisher; and the update's ``baddbmm``) on the first N rows of
   one input, N in 1, 2, 8, 64, 256: is row 0 bit-identical to the same row computed alone
   (batch 1), and how many of the N rows are? A run's batch sizes are fixed by its config (1 for
   acting and evaluation, ``probe_size`` for the probe, ``batch_size`` for the update and the
   Fisher), so a dependence here does not change a run's numbers between packs; it only means a
   row's numbers are not a function of that row alone.
3. **Pack size.** The update's ``baddbmm`` and its weight gradient over C matrices laid out as
   ``fgsf.rl.networks.NetworkRows`` lays out a pack's rows (each row padded to 64 bytes), C =
   K · heads for packs of K: is every matrix's result bit-identical to the same matrix alone,
   at one thread and at two?

    python benches/bits_by_address.py
"""

from __future__ import annotations

import platform
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F

import fgsf

OUT, IN = 256, 67  # a hidden layer fed by a locomotion task's observation and action
CRITIC = 2 * (IN * OUT + OUT + OUT * OUT + OUT + OUT + 1)  # a twin critic's parameters
BATCHES = (1, 2, 8, 64, 256)  # 1: acting, evaluation; 64: the probe; 256: update, Fisher
COUNTS = (2, 4, 8, 16, 30)  # K · heads: the twin critic of packs of 1, 2, 4, 8 and 15
ALIGN = 16  # float32 elements in 64 bytes


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def _flags() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return ", ".join(f for f in ("avx2", "fma", "avx512f", "amx_tile") if f in flags)
    return "?"


def _threads(n: int) -> None:
    torch.set_num_threads(n)
    fgsf.set_num_threads(n)


def _placed(t: torch.Tensor, offset: int) -> torch.Tensor:
    """``t``'s values at ``offset`` elements past a fresh (64-byte aligned) allocation."""
    base = torch.zeros(t.numel() + 16)
    view = base[offset : offset + t.numel()].view_as(t)
    view.copy_(t)
    return view


def _diff(a: torch.Tensor, b: torch.Tensor) -> str:
    """The largest ``|a - b|`` over the largest ``|b|`` (float32's epsilon is 1.2e-7)."""
    if torch.equal(a, b):
        return "0"
    return f"{float((a - b).abs().max() / b.abs().max()):.1e}"


def _rows(count: int, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """A ``[count, stride]`` buffer whose rows each hold ``w[c]`` then ``b[c]``, padded to 64
    bytes, as :class:`fgsf.rl.networks.NetworkRows` lays out a pack."""
    size = OUT * IN + OUT
    stride = -(-size // ALIGN) * ALIGN
    flat = torch.zeros(count, stride)
    flat[:, : OUT * IN] = w[:count].reshape(count, -1)
    flat[:, OUT * IN : size] = b[:count]
    return flat


def _baddbmm(flat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``NetworkRows.mlp``'s product on a ``[C, stride]`` buffer: weight and bias as views."""
    w = flat[:, : OUT * IN].view(-1, OUT, IN)
    b = flat[:, OUT * IN : OUT * IN + OUT]
    return torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))


def _ops() -> dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]]:
    """Each operation as a function of the tensor that gets moved, and that tensor."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(OUT, IN, generator=g) / IN**0.5
    b = torch.randn(OUT, generator=g)
    x = {n: torch.randn(n, IN, generator=g) for n in (1, 8, 64, 256)}
    delta = torch.randn(256, OUT, generator=g)
    grad = torch.randn(CRITIC, generator=g)
    ops: dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], torch.Tensor]] = {}
    for n, xs in x.items():
        ops[f"linear, batch {n}"] = (lambda w, xs=xs: F.linear(xs, w, b), w)
    ops["linear, batch 1, the input moved"] = (lambda xs: F.linear(xs, w, b), x[1])
    ops["baddbmm [2, 256, in] (the update)"] = (
        lambda w: torch.baddbmm(
            b.expand(2, 1, OUT), x[256].expand(2, -1, -1), w.mT.expand(2, -1, -1)
        ),
        w,
    )
    ops["(δ²)ᵀ(a²), batch 256 (the Fisher)"] = (
        lambda a: delta.square().T @ a.square(),
        x[256],
    )
    ops["float64 sum of squares (norms, dose)"] = (
        lambda v: v.square().sum(dtype=torch.float64).reshape(1),
        grad,
    )

    # Both step the placed copy in place: a clone would be a fresh, aligned allocation.
    def adam(p: torch.Tensor) -> torch.Tensor:
        m, v = torch.zeros_like(p), torch.zeros_like(p)
        kw = dict(lr=3e-4, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8)
        torch._fused_adam_([p], [grad], [m], [v], [], [torch.tensor(1.0)], **kw,
                           amsgrad=False, maximize=False)  # fmt: skip
        return p

    ops["fused Adam step"] = (adam, grad.clone())

    def scrub(p: torch.Tensor) -> torch.Tensor:
        fgsf.scrub_(p, grad.square(), 5e-7, seed=3)
        return p

    ops["fgsf.scrub_ (the kernel)"] = (scrub, grad.clone())
    return ops


def by_address() -> None:
    print("| operation | distinct results over 16 addresses (1 thread) | 1 vs 2 threads |")
    print("|---|---|---|")
    for name, (op, moved) in _ops().items():
        by_thread = {}
        for threads in (1, 2):
            _threads(threads)
            outs = {op(_placed(moved, k)).numpy().tobytes() for k in range(16)}
            by_thread[threads] = outs
        same = "same" if by_thread[1] == by_thread[2] else "differ"
        print(f"| {name} | {len(by_thread[1])} | {same} |")
    _threads(1)


def _batch_ops() -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    """Each product as a function of its input rows ``[N, IN]``, giving ``[N, OUT]``."""
    g = torch.Generator().manual_seed(1)
    w = torch.randn(2, OUT, IN, generator=g) / IN**0.5
    b = torch.randn(2, OUT, generator=g)
    other = torch.randn(max(BATCHES), IN, generator=g)
    flat = _rows(2, w, b)

    def baddbmm(x: torch.Tensor) -> torch.Tensor:  # matrix 0 of a twin critic's two
        return _baddbmm(flat, torch.stack([x, other[: len(x)]]))[0]

    return {
        "linear": lambda x: F.linear(x, w[0], b[0]),
        "baddbmm, matrix 0 of [2, N, in]": baddbmm,
    }


def by_batch_size() -> None:
    x = torch.randn(max(BATCHES), IN, generator=torch.Generator().manual_seed(2))
    # Every row alone in a fresh (aligned) allocation, as a batch of one is.
    alone_inputs = [x[i : i + 1].clone() for i in range(len(x))]
    print(
        "| operation | batch N | row 0 = row 0 alone (1 thread) | rows = the same row alone "
        "(1 thread) | elements that differ | largest difference / largest output "
        "| row 0 = row 0 alone (2 threads) |"
    )
    print("|---|---|---|---|---|---|---|")
    first: dict[tuple[int, int], bytes] = {}
    distinct: dict[tuple[str, int], str] = {}
    for name, op in _batch_ops().items():
        alone = {}
        for threads in (1, 2):
            _threads(threads)
            alone[threads] = torch.cat([op(xi) for xi in alone_inputs])
        for n in BATCHES:
            cells = {}
            for threads in (1, 2):
                _threads(threads)
                out, ref = op(x[:n].clone()), alone[threads][:n]
                equal = (out == ref).all(dim=1)
                cells[threads] = (bool(equal[0]), int(equal.sum()), out, ref)
                first[threads, n] = out[0].numpy().tobytes()
            (row0, same, out, ref), (row0_2, *_) = cells[1], cells[2]
            differ = f"{float((out != ref).float().mean()):.0%}"
            yes = {True: "yes", False: "**no**"}
            print(f"| {name} | {n} | {yes[row0]} | {same}/{n} | {differ} | {_diff(out, ref)} "
                  f"| {yes[row0_2]} |")  # fmt: skip
        for t in (1, 2):
            groups: dict[bytes, list[int]] = {}
            for n in BATCHES:
                groups.setdefault(first[t, n], []).append(n)
            distinct[name, t] = " | ".join(", ".join(map(str, ns)) for ns in groups.values())
    _threads(1)
    print()
    print("Batch sizes whose row 0 is bit-identical, grouped:")
    print()
    for (name, t), groups in distinct.items():
        print(f"- {name}, {t} thread{'s' * (t > 1)}: {groups}")


def by_pack_size() -> None:
    g = torch.Generator().manual_seed(3)
    top = max(COUNTS)
    w = torch.randn(top, OUT, IN, generator=g) / IN**0.5
    b = torch.randn(top, OUT, generator=g)
    x = torch.randn(top, 256, IN, generator=g)
    dz = torch.randn(top, 256, OUT, generator=g)

    def run(count: int, first: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """Matrices ``first … first + count - 1`` as one pack: outputs and weight gradients."""
        flat = _rows(count, w[first:], b[first:])
        flat.requires_grad_(True)
        z = _baddbmm(flat, x[first : first + count])
        z.backward(dz[first : first + count])
        assert flat.grad is not None
        return z.detach(), flat.grad

    print(
        "| matrices C (pack of K · heads) | forward: matrices = alone | largest difference "
        "| weight gradient: matrices = alone | largest difference | both at 2 threads |"
    )
    print("|---|---|---|---|---|---|")
    rows = {}
    for threads in (1, 2):
        _threads(threads)
        alone = [run(1, c) for c in range(top)]
        for count in COUNTS:
            z, grad = run(count)
            zs = sum(bool(torch.equal(z[c], alone[c][0][0])) for c in range(count))
            gs = sum(bool(torch.equal(grad[c], alone[c][1][0])) for c in range(count))
            zu = _diff(z[:count], torch.cat([a[0] for a in alone[:count]]))
            gu = _diff(grad[:count], torch.cat([a[1] for a in alone[:count]]))
            rows[threads, count] = (zs, zu, gs, gu)
    _threads(1)
    for count in COUNTS:
        zs, zu, gs, gu = rows[1, count]
        zs2, _, gs2, _ = rows[2, count]
        print(f"| {count} | {zs}/{count} | {zu} | {gs}/{count} | {gu} | {zs2}/{count}, "
              f"{gs2}/{count} |")  # fmt: skip


def main() -> None:
    print(f"{_cpu()} ({_flags()}), torch {torch.__version__} "
          f"({torch.backends.cpu.get_cpu_capability()})")  # fmt: skip
    print()
    print("By address and thread count:")
    print()
    by_address()
    print()
    print("By batch size (each row against the same input row computed alone, batch 1):")
    print()
    by_batch_size()
    print()
    print("By pack size (the update's baddbmm, 256 rows a matrix, each against itself alone):")
    print()
    by_pack_size()


if __name__ == "__main__":
    main()
