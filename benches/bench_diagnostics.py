"""What the diagnostics cost beside the updates they watch, side by side in this process (rounds
alternate; the figure is the median), on walker-walk's sizes (24 observations, 6 actions,
256 × 256, batch 256, probe 256) at one thread:

- ``update``: one SAC update, as a single run without step norms takes it;
- ``dose meter``: what every update pays for the dose axis (a snapshot of both networks before
  the method's hook, and its measure when the hook changed nothing, as between applications);
- ``row``: one metrics row's diagnostics (:class:`fgsf.rl.diagnostics.Diagnostics`): Fisher
  traces, dormant fractions, feature ranks, norms, distances and the policy KL; and the
  plasticity part alone (feature ranks, weight norms, distances from the weights built).

The overhead at a log interval of L updates is (dose meter + row / L) / update.

    python benches/bench_diagnostics.py [--reps 20] [--rounds 5] [--log-every 1000]
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch

from bench_update_parts import seconds  # run from benches/ or as benches/NAME.py
from fgsf.rl.diagnostics import Diagnostics
from fgsf.rl.dose import DoseMeter
from fgsf.rl.metrics import feature_ranks, last_hidden, relu_outputs
from fgsf.rl.replay import ReplayBuffer
from fgsf.rl.sac import SAC, SACConfig

OBS, ACT, BATCH, PROBE = 24, 6, 256, 256
CPU = torch.device("cpu")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--log-every", type=int, default=1000, help="updates per metrics row")
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    agent = SAC(OBS, ACT, SACConfig(), CPU)
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(10_000, OBS, ACT)
    for _ in range(5_000):
        buffer.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT), 0.5, rng.normal(size=OBS), False)
    batch = buffer.sample(BATCH, rng, CPU)
    diagnostics = Diagnostics(0, PROBE, BATCH, CPU)
    diagnostics.built(agent)
    meter = DoseMeter()
    probe = buffer.sample(PROBE, rng, CPU)

    def dose() -> None:
        meter.snapshot(agent)
        meter.measure(agent, [])

    @torch.no_grad()
    def plasticity() -> None:
        for name, h in (
            ("critic", relu_outputs(agent.critic.module, probe.obs, probe.action)),
            ("actor", relu_outputs(agent.actor.module, probe.obs)),
        ):
            net = agent.networks[name]
            [feature_ranks(f) for f in last_hidden(net.module, h)]
            float(net.flat.params.norm(dtype=torch.float64))
            float((net.flat.params - diagnostics.initial[name]).norm(dtype=torch.float64))

    parts = {
        "update": (lambda: agent.update(batch, update_target=True, step_norms=False), args.reps),
        "dose meter": (dose, args.reps * 10),
        "row": (lambda: diagnostics.row(agent, buffer), max(1, args.reps // 4)),
        "plasticity part": (plasticity, max(1, args.reps // 4)),
    }
    times: dict[str, list[float]] = {k: [] for k in parts}
    for _ in range(args.rounds):
        for name, (fn, reps) in parts.items():
            times[name].append(seconds(fn, reps))
    median = {k: statistics.median(v) for k, v in times.items()}
    for name, t in median.items():
        print(f"{name:>16}: {t * 1e3:8.3f} ms")
    update, every = median["update"], args.log_every
    print(f"at one row per {every} updates, of the update time:")
    print(f"  dose meter            {median['dose meter'] / update:7.2%}")
    print(f"  row, all diagnostics  {median['row'] / every / update:7.2%}")
    print(f"  row, plasticity part  {median['plasticity part'] / every / update:7.2%}")
    total = (median["dose meter"] + median["row"] / every) / update
    print(f"  together              {total:7.2%}")


if __name__ == "__main__":
    main()
