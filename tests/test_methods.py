"""The method registry: a new method is one file, and methods compose."""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import subprocess
import sys
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from fgsf.rl import methods
from fgsf.rl.config import TrainConfig, to_flags
from fgsf.rl.methods.redo import ReDoOptions
from fgsf.rl.methods.registry import CYCLE
from fgsf.rl.methods.reset import ResetOptions
from fgsf.rl.metrics import COLUMNS, read_metrics
from fgsf.rl.networks import Network, TwinCritic
from fgsf.rl.options import Options, Setting, setting, settings_of
from fgsf.rl.replay import Batch
from fgsf.rl.sac import SAC, SACConfig
from fgsf.rl.train import Trainer

PLUGINS = Path(__file__).parent / "plugins"


def plugin_env(tmp_path: Path) -> dict[str, str]:
    """An environment in which the toy method (tests/plugins/toy_method.py) is installed the
    way a package installs one: an ``fgsf.methods`` entry point in its distribution metadata."""
    site = tmp_path / "site"
    info = site / "fgsf_toy-0.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fgsf-toy\nVersion: 0.0\n")
    (info / "entry_points.txt").write_text("[fgsf.methods]\nshrink = toy_method\n")
    path = os.pathsep.join([str(site), str(PLUGINS), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "RAYON_NUM_THREADS": "1"}


def fgsf_cli(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fgsf.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


@pytest.mark.slow
def test_a_plugin_method_runs_through_train_report_and_plot(tiny_config, tmp_path) -> None:
    importlib.import_module("plugins.toy_method")  # its configs are built here too
    env = plugin_env(tmp_path)
    study = tmp_path / "study"
    out = str(study / "runs" / "default")
    help_text = fgsf_cli(env, "train", "--help").stdout
    assert "--shrink" in help_text and "method shrink: weight factor" in help_text
    runs = {}
    for method, extra in (("sac", []), ("shrink", ["--shrink", "0.9", "--shrink-every", "50"])):
        cfg = tiny_config(method=method, out=out)
        result = fgsf_cli(env, "train", *to_flags(cfg), *extra)
        assert result.returncode == 0, result.stderr
        runs[method] = cfg.run_dir()
    config = json.loads((runs["shrink"] / "config.json").read_text())
    assert config["method"] == "shrink" and config["options"] == {"shrink": 0.9, "shrink_every": 50}
    assert "options" not in json.loads((runs["sac"] / "config.json").read_text())
    m = read_metrics(runs["shrink"] / "metrics.csv")
    assert list(m) == [*COLUMNS, "shrinks"]
    # 600 updates after learning starts at 300, one shrink every 50 updates.
    assert m["shrinks"][-1] == 12 and np.all(np.diff(m["shrinks"]) >= 0)
    assert list(read_metrics(runs["sac"] / "metrics.csv")) == list(COLUMNS)

    report = fgsf_cli(env, "report", str(study))
    assert report.returncode == 0, report.stderr
    assert "| shrink |" in (study / "report.md").read_text()
    plot = fgsf_cli(env, "plot", str(study))
    assert plot.returncode == 0, plot.stderr
    assert (study / "figures" / "learning_curves.png").stat().st_size > 10_000

    bad = fgsf_cli(
        env, "train", *to_flags(tiny_config(method="shrink", out=out + "-bad")), "--shrink", "2"
    )
    assert bad.returncode == 2 and "--shrink must be in (0, 1], got 2.0" in bad.stderr
    foreign = fgsf_cli(
        env, "train", *to_flags(tiny_config(method="sac", out=out + "-bad")), "--shrink", "0.5"
    )
    assert foreign.returncode == 2 and "--shrink is not an option of --method sac" in foreign.stderr


def test_without_the_plugin_its_method_is_unknown(tiny_config) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "fgsf.cli", "train", *to_flags(tiny_config()), "--method", "shrink"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    registered = "sac, reset, fgsf, gaussian, shrink-perturb, fisher-sp, redo"
    assert f"unknown method 'shrink'; registered: {registered}" in result.stderr


def test_reset_and_fgsf_compose_in_one_run(tiny_config) -> None:
    cfg = tiny_config(method="reset+fgsf", reset_every=450, scrub_every=5)
    Trainer(cfg, progress=False).run()
    m = read_metrics(cfg.run_dir() / "metrics.csv")
    assert cfg.run_dir().parent.name == "reset+fgsf"
    assert m["resets"][-1] == 1  # the reset's part: at step 450 of 900
    learning = m["step"] > cfg.learning_starts
    assert np.all(m["scrub_energy_critic"][learning] > 0)  # the scrub's part, every row
    assert np.all(m["lam"] == cfg.options["lam"])


@pytest.mark.parametrize(
    ("method", "message"),
    [
        ("fgsf+gaussian", "at most one may"),
        ("fgsf+fgsf", "names a method twice"),
        ("reset+nope", "unknown method 'nope'"),
    ],
)
def test_bad_compositions_are_refused(method, message) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(method=method).validate()


def _is_float(hint: object) -> bool:
    return hint is float or hint == float | None


def _float_settings() -> list[tuple[str, str, list[Setting]]]:
    """(method, name, the method's settings) for every float setting of every registered
    method, and ("sac", name, []) for every float field of TrainConfig."""
    hints = typing.get_type_hints(TrainConfig)
    out = [("sac", f.name, []) for f in dataclasses.fields(TrainConfig) if _is_float(hints[f.name])]
    for name in methods.names():
        own = list(settings_of(methods.get(name).options))
        out += [(name, s.name, own) for s in own if _is_float(s.hint)]
    return out


@pytest.mark.slow
def test_no_float_setting_lets_nan_inf_or_a_negative_into_the_weights(tiny_config, tmp_path):
    """Each float setting at nan, inf and -0.5, the rest at their defaults: refused by a
    message naming it, or a run whose weights stay finite (every method acting every 10)."""
    assert {"lr", "sp_power", "lam"} <= {name for _, name, _ in _float_settings()}
    failures = []
    for i, (method, name, own) in enumerate(_float_settings()):
        flag = "--" + name.replace("_", "-")
        often = {s.name: 10 for s in own if s.hint is int and s.name.endswith("_every")}
        for value in ("nan", "inf", "-0.5"):
            cfg = tiny_config(
                method=method,
                steps=400,
                learning_starts=200,
                eval_every=400,
                out=str(tmp_path / f"{i}{value}"),
                **{**often, name: value},
            )
            try:
                cfg.validate()
            except ValueError as e:
                if not any(name in line or flag in line for line in str(e).splitlines()[1:]):
                    failures.append(f"{method} {flag} {value}: refused without naming it: {e}")
                continue
            trainer = Trainer(cfg, progress=False)
            trainer.run()
            nets = trainer.runs[0].agent.networks.values()
            weights = [f.params for n in nets for f in (n.flat, n.target_flat) if f is not None]
            if trainer.diverged or not all(bool(torch.isfinite(w).all()) for w in weights):
                failures.append(f"{method} {flag} {value}: accepted, and the weights went NaN")
    assert not failures, "\n".join(failures)


@dataclass(frozen=True)
class _Clash(Options):
    lam: int = setting(1, "a different lam")


def test_registering_a_taken_name_or_option_is_refused() -> None:
    with pytest.raises(ValueError, match="already registered"):
        methods.register(methods.Method("fgsf", methods.get("sac").intervention, "again"))
    with pytest.raises(ValueError, match=r"option names \['lam'\] are taken"):
        methods.register(
            methods.Method(
                "x",
                methods.get("sac").intervention,
                "x",
                options=_Clash,
            )
        )
    assert "x" not in methods.names()


def test_a_plugin_colour_is_fixed_and_builtins_keep_the_thesis_colours() -> None:
    assert methods.colour_of("fgsf") == "#d62728" and methods.colour_of("sac") == "#c9a227"
    assert methods.colour_of("shrink") == methods.colour_of("shrink") in CYCLE


def test_a_method_is_told_its_settings_and_the_runs_seed_and_sizes() -> None:
    """What a method gets instead of the run's config: each part its own settings record and
    the same RunContext."""
    cfg = TrainConfig(
        method="reset+redo", seed=7, steps=900, replay_ratio=2, batch_size=32, hidden=(16, 8)
    )
    made = cfg.intervention()
    assert isinstance(made, methods.Composite)
    context = methods.RunContext(seed=7, steps=900, replay_ratio=2.0, batch_size=32, hidden=(16, 8))
    assert [p.context for p in made.parts] == [context, context] and made.context == context
    assert [p.opts for p in made.parts] == [ResetOptions(), ReDoOptions()]


def _trained_critic() -> tuple[SAC, Network[TwinCritic]]:
    """A small agent after three updates, so every parameter has Adam moments."""
    torch.manual_seed(0)
    agent = SAC(4, 2, SACConfig(hidden=(8, 8)), torch.device("cpu"))
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        batch = Batch(
            torch.randn(16, 4, generator=g),
            torch.rand(16, 2, generator=g) * 2 - 1,
            torch.randn(16, generator=g),
            torch.randn(16, 4, generator=g),
            torch.zeros(16),
        )
        agent.update(batch, update_target=True)
    return agent, agent.critic


def test_reinit_layer_renews_one_layer_its_adam_moments_and_its_target() -> None:
    agent, critic = _trained_critic()
    rows = agent.learner.critic
    adam = rows.adam
    before = critic.flat.vector().clone()
    first, last = critic.layers[0], critic.layers[-1]
    slices = critic.flat.slices()
    critic.reinit_layer(len(critic.layers) - 1)
    assert torch.equal(first.weight, before[: first.weight.numel()].view_as(first.weight))
    assert not torch.equal(critic.flat.vector(), before)
    renewed = [slices[n] for n in slices if n.startswith("q2.4.")]  # the last nn.Linear's
    kept = [slices[n] for n in slices if not n.startswith("q2.4.")]
    m, v, born = (rows.layout.gather(t[0]) for t in (adam.m, adam.v, adam.born))
    for s in renewed:  # a fresh optimiser's: no moments, its bias correction from step 1
        assert not m[s].any() and not v[s].any()
        assert torch.equal(born[s], adam.steps[0].expand(s.stop - s.start))
    for s in kept:
        assert m[s].any() and not born[s].any()
    assert critic.target is not None
    twin = [m for m in critic.target.modules() if isinstance(m, torch.nn.Linear)][-1]
    assert torch.equal(twin.weight, last.weight) and torch.equal(twin.bias, last.bias)
    assert last.weight.data_ptr() >= critic.flat.params.data_ptr()  # still a view of the buffer


def test_which_arm_a_run_is_a_control_of_is_its_methods_record_to_say(monkeypatch) -> None:
    """The matched Gaussian is read against the method it matches, at its settings and with
    the options that method shares; a fisher-sp selecting otherwise against its own Fisher
    selection; a plugin's ``control_of`` is read the same way, and no other run is a control."""
    from fgsf.study.controls import control_target

    matched = TrainConfig(method="gaussian", noise_match="fgsf", lam=5e-3, scrub_every=3)
    method, settings, options = control_target(matched)
    assert (method, settings["task"]) == ("fgsf", matched.task)
    assert options["lam"] == 5e-3 and options["scrub_every"] == 3 and "noise_match" not in options
    shuffled = TrainConfig(method="fisher-sp", sp_select="shuffled", sp_alpha=0.4)
    target = control_target(shuffled)
    assert target and target[0] == "fisher-sp"
    assert target[2]["sp_select"] == "fisher" and target[2]["sp_alpha"] == 0.4
    assert control_target(TrainConfig(method="fgsf")) is None
    assert control_target(TrainConfig(method="gaussian")) is None
    importlib.import_module("plugins.toy_method")
    toy = methods.get("shrink")
    registry = methods.registry._REGISTRY
    monkeypatch.setitem(
        registry, "shrink", dataclasses.replace(toy, control_of=lambda o: ("sac", {}))
    )
    assert control_target(TrainConfig(method="shrink"))[0] == "sac"
