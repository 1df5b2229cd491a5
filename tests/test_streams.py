"""A method draws from streams of its own (fgsf 0.2.0 on): one whose action changes nothing,
acting every few updates with its Fisher measured each time, leaves the run SAC's bit for bit,
so every arm of a study explores and replays as SAC does."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fgsf.rl import checkpoint
from fgsf.rl.dose import DoseMeter
from fgsf.rl.metrics import read_metrics
from fgsf.rl.train import Trainer

# Each method with settings under which its action is the identity: noise of strength 0, a
# shrink of 1 toward a fresh draw of weight 0. Each still draws what it would (fresh weights, a
# shuffle, the Fisher's sampled targets and actions, noise) at every application.
NO_OPS = {
    "fgsf": {"lam": 0.0, "scrub_every": 2},
    "gaussian": {"noise_match": "fgsf", "lam": 0.0, "scrub_every": 3},
    "shrink-perturb": {"sp_alpha": 1.0, "sp_perturb": 0.0, "sp_every": 40},
    "fisher-sp": {"sp_alpha": 1.0, "sp_perturb": 0.0, "sp_every": 40, "sp_select": "shuffled"},
}


def _sac_columns(path) -> dict[str, np.ndarray]:
    """SAC's metrics.csv columns, less the wall-clock ones and the dose (which measures what
    a method did: NaN where none acted, 0 for an action that changed nothing)."""
    dose = DoseMeter().columns()
    return {
        k: v for k, v in read_metrics(path).items() if not k.startswith("time_") and k not in dose
    }


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(NO_OPS))
def test_a_method_that_changes_nothing_leaves_the_run_sacs(tiny_config, method) -> None:
    sac = tiny_config(method="sac", steps=600)
    Trainer(sac, progress=False).run()
    arm = tiny_config(method=method, steps=600, **NO_OPS[method])
    Trainer(arm, progress=False).run()

    ours = read_metrics(arm.run_dir() / "metrics.csv")
    theirs = _sac_columns(sac.run_dir() / "metrics.csv")
    if "scrub_energy_critic" in ours:  # it did act, on the Fisher it measured
        assert np.all(np.isfinite(ours["scrub_std_p50_critic"][ours["step"] > 300]))
    for name, column in theirs.items():
        np.testing.assert_array_equal(ours[name], column, err_msg=f"{method}: column {name}")
    mine, sacs = (checkpoint.load(c.run_dir())["agent"] for c in (arm, sac))
    for name in ("actor", "critic", "critic_target", "noise"):
        assert torch.equal(mine[name], sacs[name]), f"{method}: the agent's {name}"
