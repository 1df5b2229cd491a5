"""Where fgsf plot marks resets, which points of the dose figure share a line, and what the
legend says of seeds."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import matplotlib.image
import numpy as np

from fgsf.rl.config import TrainConfig
from fgsf.study.plots import (
    FIGURES,
    _by_arm_figure,
    _legend_and_title,
    _line_of,
    _markers,
    _panel_groups,
    _with_seeds,
)
from fgsf.study.results import Group, RunRecord


def test_a_reset_is_marked_at_its_own_step_not_at_the_next_row() -> None:
    """A reset at step s acts after row s is logged, so row s + log_every is the first to count
    it; the marker belongs at s. A reset right after priming, at learning start, is not
    marked twice."""
    cfg = TrainConfig(method="reset", learning_starts=100, reset_every=300, steps=700)
    steps = np.arange(100, 701, 100)
    resets = np.array([0, 1, 1, 2, 2, 2, 3])  # priming's reset after row 100; at 300 and 600
    record = RunRecord("default", cfg, {"step": steps, "resets": resets}, True)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, ax = plt.subplots()
    _markers(ax, [record])
    assert sorted(line.get_xdata()[0] for line in ax.get_lines()) == [100, 300, 600]
    plt.close("all")


def test_the_dose_figure_gives_each_selection_and_the_shrink_a_line_of_its_own() -> None:
    """fisher-sp's controls are other selections, not other doses: one line each, as FGSF
    with the shrink; S&P at any (α, p) stays on its method's one line."""

    def line(method: str, variant: str, **options: object) -> tuple[str, str]:
        cfg = TrainConfig(method=method, **options)
        return _line_of(
            Group(variant, "cartpole-balance", method), [RunRecord(variant, cfg, {}, True)]
        )

    assert line("fisher-sp", "fsp=0.4,0.1") == ("fisher-sp", "fisher-sp")
    assert line("fisher-sp", "fsp=0.8,0.2", sp_alpha=0.8) == ("fisher-sp", "fisher-sp")
    assert line("fisher-sp", "x", sp_select="shuffled") == ("fisher-sp", "fisher-sp, shuffled")
    assert line("fisher-sp", "x", sp_select="inverse") == ("fisher-sp", "fisher-sp, inverse")
    assert line("fgsf", "lam=0.5,shrink", scrub_shrink=True) == ("fgsf", "fgsf, shrink")
    assert line("fgsf", "lam=0.5") == ("fgsf", "fgsf")
    assert line("shrink-perturb", "sp=0.18,0.1", sp_alpha=0.18) == ("shrink-perturb",) * 2


def _record(variant: str, method: str, seed: int) -> tuple[Group, RunRecord]:
    cfg = TrainConfig(task="cartpole-balance", method=method, seed=seed, eval_every=100)
    steps = np.arange(100, 1001, 100)
    metrics = {
        "step": steps,
        "eval_return": np.linspace(100, 500, len(steps)) + seed,
        "episode_return": np.full(len(steps), np.nan),
        "resets": np.zeros(len(steps)),
    }
    return Group(variant, cfg.task, method), RunRecord(variant, cfg, metrics, True)


def test_a_crowded_figure_is_also_drawn_arm_by_arm_beside_sac(tmp_path: Path) -> None:
    """Five groups in one task's panel: the figure comes again as small multiples, a panel
    per arm with SAC beside it; four fit in one panel and get none."""
    matplotlib.use("Agg")
    arms = [("default", "sac"), ("default", "fgsf"), ("lam=5e-06", "fgsf"), ("noise", "gaussian")]
    groups: dict[Group, list[RunRecord]] = {}
    for variant, method in [*arms, ("law=absolute", "fgsf")]:
        for seed in (0, 1):
            g, r = _record(variant, method, seed)
            groups.setdefault(g, []).append(r)
    variants = sorted({g.variant for g in groups})
    few = {g: runs for g, runs in groups.items() if (g.variant, g.method) in arms}
    assert _by_arm_figure(few, ["cartpole-balance"], variants, FIGURES[0], "t", tmp_path) == []
    paths = _by_arm_figure(groups, ["cartpole-balance"], variants, FIGURES[0], "t", tmp_path)
    assert [p.name for p in paths] == ["learning_curves_by_arm.png", "learning_curves_by_arm.pdf"]
    image = matplotlib.image.imread(paths[0])
    assert image.shape[1] > 4 * image.shape[0] / 2  # four panels side by side: default and 3 arms


def test_an_arms_panel_holds_the_arm_beside_every_sac_and_the_base_variants_fgsf() -> None:
    """A control is read against SAC (under each of its variants: here another head) and
    against FGSF, so its panel holds them; FGSF at another setting is an arm, not a reference.
    The base variant's panel keeps its reset."""
    cells = [("default", m) for m in ("sac", "reset", "fgsf")]
    cells += [("log_std=clip", "sac"), ("noise_match=fgsf", "gaussian"), ("lam=5e-06", "fgsf")]
    groups = {g: [r] for g, r in (_record(variant, method, 0) for variant, method in cells)}

    def panel(variant: str) -> set[tuple[str, str]]:
        here = _panel_groups(groups, "cartpole-balance", variant, "default")
        return {(g.variant, g.method) for g in here}

    references = {("default", "sac"), ("log_std=clip", "sac"), ("default", "fgsf")}
    assert panel("noise_match=fgsf") == references | {("noise_match=fgsf", "gaussian")}
    assert panel("lam=5e-06") == references | {("lam=5e-06", "fgsf")}
    assert panel("default") == set(cells[:4])
    assert _panel_groups(groups, "cheetah-run", "default", "default") == {}


def test_a_legend_entry_names_the_seed_counts_of_every_panel() -> None:
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, squeeze=False)
    for ax, seeds in zip(axes.flat, (1, 3)):  # a task with one SAC run so far, one with three
        ax.plot([0, 1], [0, 1], label=_with_seeds("sac", {seeds}))
        ax.plot([0, 1], [1, 0], label="random policy")
    axes.flat[1].plot([0, 1], [0, 0], label=_with_seeds("fgsf", {1}))
    _legend_and_title(figure, axes, 2, "t")
    labels = [t.get_text() for t in figure.legends[0].get_texts()]
    assert labels == ["sac (1–3 seeds)", "random policy", "fgsf (1 seed)"]
    plt.close(figure)
