"""What the one SAC update is built from, each part against its alternative, side by side in
this process (rounds alternate; the figure is the median), on walker-walk's sizes (24
observations, 6 actions, 256 × 256, batch 256) at one member and one thread:

- ``twin critic``: both critics as one batched MLP on the critic axis (what the learner does)
  against one MLP call per critic, forward and backward to the weights;
- ``adam``: an Adam step of the critic's row by torch's fused kernel (``RowAdam.step``)
  against the elementwise formula (the path of a row with aged elements);
- ``compile``: the batched critic's forward and backward eager against ``torch.compile``'s
  (its compile time reported apart);
- ``layout``: one whole SAC update (``Learner.update``) with rows padded to 64-byte blocks
  (``RowLayout``'s default) against the same rows without padding (``align=1``, the layout
  before the padding), on the same batch.

    python benches/bench_update_parts.py [--reps 50] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from fgsf.rl.adam import RowAdam
from fgsf.rl.networks import Actor, NetworkRows, TwinCritic, mlp
from fgsf.rl.replay import Batch
from fgsf.rl.sac import NO_FISHER, Learner, SACConfig

OBS, ACT, BATCH, HIDDEN = 24, 6, 256, (256, 256)
CPU = torch.device("cpu")


def seconds(fn: Callable[[], object], reps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def critic_rows() -> NetworkRows:
    rows = NetworkRows(TwinCritic(OBS, ACT, HIDDEN), 1, 3e-4, target=False, heads=2, device=CPU)
    with torch.no_grad():
        rows.params.normal_(0, 0.05)
    return rows


def learner(align: int | None) -> Learner:
    """A one-member learner on walker-walk's sizes; ``align`` replaces its rows' padding."""
    cfg = SACConfig(hidden=HIDDEN)
    sac = Learner(1, OBS, ACT, cfg, CPU)
    if align is not None:
        dims = (OBS, ACT, HIDDEN)
        sac.actor = NetworkRows(Actor(*dims), 1, cfg.lr, target=False, heads=1, device=CPU,
                                align=align)  # fmt: skip
        sac.critic = NetworkRows(TwinCritic(*dims), 1, cfg.lr, target=True, heads=2,
                                 device=CPU, align=align)  # fmt: skip
    torch.manual_seed(0)
    sac.member(0)
    return sac


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = critic_rows()
    x = torch.randn(1, BATCH, OBS + ACT)
    half = rows.params.shape[1] // 2

    def batched() -> None:
        both = x.expand(2, -1, -1)
        torch.autograd.grad(rows.mlp(rows.params, both, None).sum(), [rows.params])

    q = NetworkRows(mlp(OBS + ACT, HIDDEN, 1), 1, 3e-4, target=False, heads=1, device=CPU)

    def per_head() -> None:
        heads = (q.mlp(rows.params[:, h * half : (h + 1) * half], x, None) for h in (0, 1))
        torch.autograd.grad(sum(out.sum() for out in heads), [rows.params])

    adam, aged = RowAdam((1, 2 * half), 3e-4, CPU), RowAdam((1, 2 * half), 3e-4, CPU)
    aged.forget(0, slice(0, 1))  # one aged element: the whole row takes the elementwise path
    weights, grad = torch.randn(1, 2 * half), torch.randn(1, 2 * half)
    compiled = torch.compile(rows.mlp, dynamic=False)
    t0 = time.perf_counter()
    torch.autograd.grad(compiled(rows.params, x.expand(2, -1, -1), None).sum(), [rows.params])
    compile_seconds = time.perf_counter() - t0

    def compiled_step() -> None:
        both = x.expand(2, -1, -1)
        torch.autograd.grad(compiled(rows.params, both, None).sum(), [rows.params])

    g = torch.Generator().manual_seed(0)
    batch = [
        Batch(
            torch.randn(BATCH, OBS, generator=g),
            torch.rand(BATCH, ACT, generator=g) * 2 - 1,
            torch.randn(BATCH, generator=g),
            torch.randn(BATCH, OBS, generator=g),
            torch.zeros(BATCH),
        )
    ]
    padded, plain = learner(None), learner(1)
    asks = [NO_FISHER]

    contenders = {
        ("twin critic", "one batched MLP"): batched,
        ("twin critic", "one MLP per critic"): per_head,
        ("adam", "fused kernel"): lambda: adam.step(weights, grad),
        ("adam", "elementwise formula"): lambda: aged.step(weights, grad),
        ("compile", "eager"): batched,
        ("compile", "torch.compile"): compiled_step,
        ("layout", "padded rows"): lambda: padded.update(batch, asks, update_target=True),
        ("layout", "no padding"): lambda: plain.update(batch, asks, update_target=True),
    }
    times: dict[tuple[str, str], list[float]] = {k: [] for k in contenders}
    for _ in range(args.rounds):
        for key, fn in contenders.items():
            times[key].append(seconds(fn, args.reps))
    print(f"walker-walk sizes, 256x256, batch {BATCH}, 1 thread, torch {torch.__version__}")
    print(f"torch.compile's first call (compiling): {compile_seconds:.1f} s")
    print("| part | contender | ms | × the first |")
    print("|---|---|---|---|")
    first: dict[str, float] = {}
    for (part, name), values in times.items():
        ms = 1e3 * statistics.median(values)
        first.setdefault(part, ms)
        print(f"| {part} | {name} | {ms:.3f} | {ms / first[part]:.2f} |")


if __name__ == "__main__":
    main()
