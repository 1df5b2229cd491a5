"""What fgsf plot's figures must show a reader at a glance, checked on the matplotlib figures
themselves: one task per row of panels, never one legend for two tasks; at most four arms a
panel, told apart by line style as well as colour; every panel its own y-axis (an arm that
diverges gets a panel of its own); every y label says what its line and band are (seed_interval's
mean and range below 5 seeds, its IQM and bootstrap interval from 5); resets and learning start
named in the legend; the dose figure a line per method and knob, fisher-sp's selections not a
dose, its labels apart. Also where resets are marked and which points share a dose line."""

from __future__ import annotations

import importlib
import itertools
from pathlib import Path

import matplotlib
import matplotlib.image
import numpy as np
import pytest

from fgsf.rl.config import TrainConfig
from fgsf.study.plots import FIGURES, MAX_ARMS
from fgsf.study.plots.by_arm import _by_arm_figure, _by_arm_plot, _panel_groups
from fgsf.study.plots.diagnostics import PLASTICITY, _phase_plot, _plasticity_plot
from fgsf.study.plots.dose import _area, _dose_plot, _line_of
from fgsf.study.plots.drawing import _curve_plot, _markers
from fgsf.study.plots.panels import MARKER_LABELS, RESET, _aggregate
from fgsf.study.results import Group, RunRecord

matplotlib.use("Agg")
LEARNING = FIGURES[0]
TRACE = next(f for f in FIGURES if f.name == "fisher_trace_critic")
WEIGHTS = [f"{name}_{net}" for name, _, _ in PLASTICITY for net in ("critic", "actor")]
COLUMNS = [
    "trace_actor",
    "trace_critic",
    "kl_critic",
    "kl_actor",
    "dormant_critic",
    "dormant_actor",
    "time_total",
    *WEIGHTS,
]


def _record(
    variant: str,
    method: str,
    seed: int,
    task: str = "cartpole-balance",
    *,
    scale: float = 1.0,
    resets: tuple[int, ...] = (),
    dose: tuple[float, int] | None = None,
    area: float = 0.0,
    **options: object,
) -> tuple[Group, RunRecord]:
    """A finished run of 1,000 steps, a row per 100 (learning starts at 100); every column
    of the figures (``scale`` times a slow rise), resets after the rows of ``resets``, and
    (dose, applications) of the critic."""
    cfg = TrainConfig(
        task=task,
        method=method,
        seed=seed,
        eval_every=100,
        learning_starts=100,
        steps=1000,
        **options,  # type: ignore[arg-type]
    )
    steps = np.arange(100, 1001, 100)
    n = len(steps)
    metrics = {
        "step": steps,
        "eval_return": np.linspace(100, 500, n) + 10 * seed + area,
        "episode_return": np.full(n, np.nan),
        "resets": np.array([sum(s > r for r in resets) for s in steps], float),
    }
    for column in COLUMNS:
        metrics[column] = scale * np.linspace(1.0, 2.0, n) * (1 + 0.1 * seed)
    metrics["trace_critic"] = scale * np.exp(-(((steps - 400) / 250.0) ** 2)) * (1 + 0.1 * seed)
    if dose is not None:
        metrics["dose_total_critic"] = np.full(n, dose[0] * dose[1])
        metrics["applied_critic"] = np.full(n, float(dose[1]))
    return Group(variant, cfg.task, method), RunRecord(variant, cfg, metrics, True)


def _study(cells: list[tuple], seeds: int = 3) -> dict[Group, list[RunRecord]]:
    """(variant, method, task, keyword arguments of _record) cells, ``seeds`` runs each."""
    groups: dict[Group, list[RunRecord]] = {}
    for variant, method, task, kwargs in cells:
        for seed in range(seeds):
            g, r = _record(variant, method, seed, task, **kwargs)
            groups.setdefault(g, []).append(r)
    return groups


# The thesis's study in small: on one task nine arms (two SAC heads, a reset, FGSF, its matched
# Gaussian, FGSF at two other λ, the absolute law whose trace diverges, a Gaussian at the
# thesis's noise), on the other three.
THESIS = [
    ("default", "sac", "quadruped-walk", {}),
    ("log_std=clip", "sac", "quadruped-walk", {"log_std": "clip"}),
    ("default", "reset", "quadruped-walk", {"resets": (300, 600), "reset_every": 300}),
    ("default", "fgsf", "quadruped-walk", {}),
    ("noise_match=fgsf", "gaussian", "quadruped-walk", {"noise_match": "fgsf"}),
    ("lam=5e-08", "fgsf", "quadruped-walk", {"lam": 5e-8}),
    ("lam=5e-06", "fgsf", "quadruped-walk", {"lam": 5e-6}),
    ("law=absolute", "fgsf", "quadruped-walk", {"law": "absolute", "scale": 1e9}),
    ("thesis-noise", "gaussian", "quadruped-walk", {}),
    ("default", "sac", "cheetah-run", {}),
    ("default", "fgsf", "cheetah-run", {}),
    ("noise_match=fgsf", "gaussian", "cheetah-run", {"noise_match": "fgsf"}),
]
TASKS = ["cheetah-run", "quadruped-walk"]


def _variants(groups: dict[Group, list[RunRecord]]) -> list[str]:
    return sorted({g.variant for g in groups})


def _arm_lines(ax: matplotlib.axes.Axes) -> list[matplotlib.lines.Line2D]:
    """The panel's arms' lines: its labelled lines but the markers and the random policy."""
    return [
        line
        for line in ax.get_lines()
        if not line.get_label().startswith("_") and line.get_label() not in MARKER_LABELS
    ]


def _legend(ax: matplotlib.axes.Axes) -> list[str]:
    legend = ax.get_legend()
    return [t.get_text().replace("\n", " ") for t in legend.get_texts()] if legend else []


def _rows(figure: matplotlib.figure.Figure) -> dict[float, list[matplotlib.axes.Axes]]:
    """The figure's visible panels by the height of their row."""
    rows: dict[float, list[matplotlib.axes.Axes]] = {}
    for ax in figure.axes:
        if ax.get_visible():
            rows.setdefault(round(ax.get_position().y0, 3), []).append(ax)
    return rows


def _check_panels(figure: matplotlib.figure.Figure, tasks: list[str]) -> None:
    """The rules every panel of a curve figure keeps."""
    figure.canvas.draw()
    assert not figure.legends, "a legend for the whole figure would span its tasks"
    for row in _rows(figure).values():
        row_tasks = {t for ax in row for t in tasks if ax.get_title().startswith(t)}
        assert len(row_tasks) == 1, [ax.get_title() for ax in row]
    for ax in figure.axes:
        if not ax.get_visible():
            continue
        lines = _arm_lines(ax)
        assert 1 <= len(lines) <= MAX_ARMS, (ax.get_title(), [x.get_label() for x in lines])
        styles = [str(line.get_linestyle()) for line in lines]
        assert len(set(styles)) == len(styles), (ax.get_title(), styles)
        assert ax.get_shared_y_axes().get_siblings(ax) == [ax]
        assert "line:" in ax.get_ylabel() and "band:" in ax.get_ylabel(), ax.get_ylabel()
        assert "mean" in ax.get_ylabel()
        legend = _legend(ax)
        assert all(any(t.startswith(line.get_label()[:20]) for t in legend) for line in lines)


@pytest.mark.parametrize("fig", [LEARNING, TRACE], ids=lambda f: f.name)
def test_every_panel_holds_at_most_four_arms_of_one_task_each_its_own_y_axis_and_legend(
    fig: object,
) -> None:
    groups = _study(THESIS)
    figure = _curve_plot(groups, TASKS, _variants(groups), fig, "t")  # type: ignore[arg-type]
    _check_panels(figure, TASKS)
    # Every arm is drawn, the references (SAC) in every panel of their task.
    drawn = {(ax.get_title().split(" ")[0], line.get_label()) for ax in figure.axes
             for line in _arm_lines(ax)}  # fmt: skip
    assert len({label for _, label in drawn}) == len({g.label(9) for g in groups})
    quadruped = [ax for ax in figure.axes if ax.get_title().startswith("quadruped-walk")]
    assert len(quadruped) >= 3
    for ax in quadruped:
        labels = [line.get_label() for line in _arm_lines(ax)]
        assert any(label.startswith("sac, default") for label in labels)
    # The matched Gaussian is drawn beside the FGSF it is matched to.
    for ax in figure.axes:
        labels = " ".join(line.get_label() for line in _arm_lines(ax))
        if "gaussian, noise_match=fgsf" in labels:
            assert "fgsf, default" in labels
    matplotlib.pyplot.close(figure)


def test_a_task_whose_curves_swap_order_at_every_other_point_gets_one_arm_a_panel() -> None:
    # cheetah-run's three arms rise apart (never crossing); quadruped-walk's five are the
    # same return plus independent noise (fixed seed), which swaps their order about every
    # other evaluation: far above TANGLED (1/3), as the thesis's 10^5-step quadruped did (0.39).
    cells = [(v, m, "quadruped-walk", {}) for v, m in
             [("default", "sac"), ("default", "fgsf"), ("default", "reset"),
              ("lam=5e-08", "fgsf"), ("default", "gaussian")]]  # fmt: skip
    cells += [("default", m, "cheetah-run", {"area": 50.0 * i})
              for i, m in enumerate(("sac", "fgsf", "gaussian"))]  # fmt: skip
    groups = _study(cells)
    noise = np.random.default_rng(0)
    for g, runs in groups.items():
        if g.task == "quadruped-walk":
            for r in runs:
                r.metrics["eval_return"] = 150 + 60 * noise.standard_normal(10)
    figure = _curve_plot(groups, TASKS, _variants(groups), LEARNING, "t")
    _check_panels(figure, TASKS)
    by_task = {t: [ax for ax in figure.axes if ax.get_visible() and ax.get_title().startswith(t)]
               for t in TASKS}  # fmt: skip
    assert len(by_task["quadruped-walk"]) == 4  # four arms, each beside SAC
    for ax in by_task["quadruped-walk"]:
        labels = [line.get_label() for line in _arm_lines(ax)]
        assert len(labels) == 2 and labels[1].startswith("sac, default"), labels
    assert len(by_task["cheetah-run"]) == 1  # ordered curves share a panel
    matplotlib.pyplot.close(figure)


def test_sac_with_another_head_differs_from_sac_by_line_style_not_colour_alone() -> None:
    groups = _study(THESIS)
    figure = _curve_plot(groups, TASKS, _variants(groups), LEARNING, "t")
    for ax in figure.axes:
        sac = {
            line.get_label().split(" (")[0]: line
            for line in _arm_lines(ax)
            if line.get_label().startswith("sac")
        }
        if len(sac) == 2:
            a, b = sac.values()
            assert a.get_linestyle() != b.get_linestyle()
            break
    else:
        raise AssertionError("no panel holds both SACs")
    matplotlib.pyplot.close(figure)


def test_a_diverging_arm_gets_a_panel_of_its_own_and_flattens_no_other() -> None:
    """The absolute law's Tr(F) a billion times SAC's: alone beside the references, and every
    other panel's y-axis spans the others' traces only."""
    groups = _study(THESIS)
    figure = _curve_plot(groups, TASKS, _variants(groups), TRACE, "t")
    figure.canvas.draw()
    for ax in figure.axes:
        labels = [line.get_label() for line in _arm_lines(ax)]
        if any("law=absolute" in label for label in labels):
            assert all(label.startswith(("sac", "fgsf, law")) for label in labels), labels
            assert ax.get_ylim()[1] > 1e8
        elif ax.get_visible():
            assert ax.get_ylim()[1] < 1e3, (ax.get_title(), ax.get_ylim())
    matplotlib.pyplot.close(figure)


def test_resets_and_learning_start_are_named_in_the_legend_of_a_panel_that_draws_them() -> None:
    groups = _study(THESIS)
    figure = _curve_plot(groups, TASKS, _variants(groups), LEARNING, "t")
    for ax in (ax for ax in figure.axes if ax.get_visible()):
        legend = _legend(ax)
        assert "learning starts" in legend
        has_reset_arm = any(line.get_label().startswith("reset") for line in _arm_lines(ax))
        assert (RESET in legend) == has_reset_arm, (ax.get_title(), legend)
    matplotlib.pyplot.close(figure)


def test_a_reset_is_marked_at_its_own_step_not_at_the_next_row() -> None:
    """A reset at step s acts after row s is logged, so row s + log_every is the first to count
    it; the marker belongs at s. A reset right after priming, at learning start, is not
    marked twice. The first of each kind is named in the legend."""
    cfg = TrainConfig(method="reset", learning_starts=100, reset_every=300, steps=700)
    steps = np.arange(100, 701, 100)
    resets = np.array([0, 1, 1, 2, 2, 2, 3])  # priming's reset after row 100; at 300 and 600
    record = RunRecord("default", cfg, {"step": steps, "resets": resets}, True)
    import matplotlib.pyplot as plt

    _, ax = plt.subplots()
    _markers(ax, [record])
    assert sorted(line.get_xdata()[0] for line in ax.get_lines()) == [100, 300, 600]
    assert sorted(ax.get_legend_handles_labels()[1]) == ["learning starts", "reset"]
    plt.close("all")


def test_the_curves_summarise_seeds_by_seed_interval_and_say_which() -> None:
    """Below 5 seeds the mean and the seeds' range; from 5 the IQM and a bootstrap interval
    inside the range; the y label names them."""
    few = _study([("default", "sac", "cheetah-run", {})], seeds=3)
    runs = next(iter(few.values()))
    curve = _aggregate(runs, LEARNING)
    returns = np.stack([r.metrics["eval_return"] for r in runs])
    assert np.allclose(curve.centre, returns.mean(0))
    assert np.allclose(curve.low, returns.min(0)) and np.allclose(curve.high, returns.max(0))
    assert curve.kinds == {"range"}

    many = _study([("default", "sac", "cheetah-run", {})], seeds=5)
    runs = next(iter(many.values()))
    runs[4].metrics["eval_return"] = runs[4].metrics["eval_return"] + 1e4  # an outlier
    curve = _aggregate(runs, LEARNING)
    assert curve.kinds == {"bootstrap"}
    returns = np.stack([r.metrics["eval_return"] for r in runs])
    assert np.allclose(curve.centre, np.sort(returns, 0)[1:4].mean(0))  # the IQM, not the mean
    assert (curve.high < returns.max(0)).all()
    figure = _curve_plot(many, ["cheetah-run"], ["default"], LEARNING, "t")
    assert "IQM" in figure.axes[0].get_ylabel() and "bootstrap" in figure.axes[0].get_ylabel()
    matplotlib.pyplot.close(figure)


def test_a_crowded_figure_is_also_drawn_arm_by_arm_beside_sac(tmp_path: Path) -> None:
    """Five groups in one task's panel: the figure comes again as small multiples, a panel
    per arm with SAC beside it; four fit in one panel and get none."""
    arms = [("default", "sac"), ("default", "fgsf"), ("lam=5e-06", "fgsf"), ("noise", "gaussian")]
    groups = _study([(v, m, "cartpole-balance", {}) for v, m in [*arms, ("law=absolute", "fgsf")]])
    variants = _variants(groups)
    few = {g: runs for g, runs in groups.items() if (g.variant, g.method) in arms}
    assert _by_arm_figure(few, ["cartpole-balance"], variants, LEARNING, "t", tmp_path) == []
    paths = _by_arm_figure(groups, ["cartpole-balance"], variants, LEARNING, "t", tmp_path)
    assert [p.name for p in paths] == ["learning_curves_by_arm.png", "learning_curves_by_arm.pdf"]
    image = matplotlib.image.imread(paths[0])
    assert image.shape[1] > 4 * image.shape[0] / 2  # four panels side by side: default and 3 arms


def test_the_small_multiples_keep_one_task_a_row_and_four_arms_a_panel() -> None:
    groups = _study(THESIS)
    figure = _by_arm_plot(groups, TASKS, _variants(groups), TRACE, "t")
    assert figure is not None
    _check_panels(figure, TASKS)
    matplotlib.pyplot.close(figure)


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


def test_the_phase_and_plasticity_figures_keep_one_task_a_row_and_say_what_they_show() -> None:
    groups = _study(THESIS)
    figure = _phase_plot(groups, TASKS, "t")
    figure.canvas.draw()
    assert not figure.legends
    for row in _rows(figure).values():
        assert len({ax.get_title().split(" ")[0].rstrip(":") for ax in row}) == 1
        assert sum(ax.get_legend() is not None for ax in row) == 1
        assert all("line:" in ax.get_ylabel() for ax in row)
    matplotlib.pyplot.close(figure)
    here = {g: runs for g, runs in groups.items() if g.task == "quadruped-walk"}
    figure = _plasticity_plot(here, _variants(groups), "quadruped-walk", "t")
    assert figure is not None
    figure.canvas.draw()
    for ax in figure.axes:
        lines = _arm_lines(ax)
        assert 1 <= len(lines) <= MAX_ARMS
        assert len({str(line.get_linestyle()) for line in lines}) == len(lines)
        assert ax.get_shared_y_axes().get_siblings(ax) == [ax]
        assert "line:" in ax.get_ylabel() and "band:" in ax.get_ylabel()
    matplotlib.pyplot.close(figure)


def test_the_dose_figure_gives_each_selection_and_the_shrink_a_line_of_its_own() -> None:
    """fisher-sp's controls are other selections, not other doses: one line each, as FGSF
    with the shrink; S&P at any (α, p) stays on its method's one line."""

    def line(method: str, variant: str, **options: object) -> tuple[str, str]:
        cfg = TrainConfig(method=method, **options)  # type: ignore[arg-type]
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
    assert line("gaussian", "lam=0.5", noise_match="fgsf") == (
        "gaussian",
        "gaussian, matched to fgsf",
    )


# The dose study in small, with the selective study's fisher-sp: FGSF and its matched Gaussian
# across λ at (nearly) the same doses, S&P across (α, p), ReDo across τ, fisher-sp across
# (α, p) and at one of them selecting otherwise, a reset once, SAC primed and not.
DOSE = [
    ("prime_updates=0", "sac", "cartpole-balance", {"area": 250.0}),
    ("prime_updates=10000", "sac", "cartpole-balance", {"prime_updates": 10000}),
    ("reset", "reset", "cartpole-balance", {"dose": (1.7, 1), "area": 300.0}),
    *(
        (
            f"lam={lam:g}",
            method,
            "cartpole-balance",
            {
                "lam": lam,
                "dose": (lam * (1.02 if method == "gaussian" else 1.0), 20),
                **({"noise_match": "fgsf"} if method == "gaussian" else {}),
            },
        )
        for lam in (5e-9, 5e-7, 5e-5, 5e-3)
        for method in ("fgsf", "gaussian")
    ),  # fmt: skip
    *(
        (
            f"sp={a},{p}",
            "shrink-perturb",
            "cartpole-balance",
            {"sp_alpha": a, "sp_perturb": p, "dose": (d, 3), "area": 100.0 * d},
        )
        for a, p, d in ((0.8, 0.2, 0.06), (0.4, 0.1, 0.4), (0.5, 0.5, 0.45))
    ),  # fmt: skip
    *(
        (f"redo_tau={t}", "redo", "cartpole-balance", {"redo_tau": t, "dose": (d, 5)})
        for t, d in ((0.025, 0.07), (0.1, 0.2))
    ),
    *(
        (
            f"fsp={a},{p}" + (f",{s}" if s != "fisher" else ""),
            "fisher-sp",
            "cartpole-balance",
            {"sp_alpha": a, "sp_perturb": p, "sp_select": s, "dose": (d, 2)},
        )
        for a, p, s, d in (
            (0.4, 0.1, "fisher", 0.35),
            (0.8, 0.2, "fisher", 0.07),
            (0.4, 0.1, "shuffled", 0.5),
            (0.4, 0.1, "inverse", 0.7),
        )
    ),  # fmt: skip
]


def test_the_dose_figure_draws_a_line_per_method_and_knob_four_a_panel_labels_apart() -> None:
    """At most four lines a panel (a line over a knob, or a reference's band), the points of
    controls and of methods that act once beside them, each control labelled by what it
    changes; labels apart from each other and inside the panel; areas from 0; the two
    references in colours of their own."""
    groups = _study(DOSE)
    figure = _dose_plot(groups, ["cartpole-balance"], "t")
    assert figure is not None
    figure.canvas.draw()
    renderer = figure.canvas.get_renderer()  # type: ignore[attr-defined]
    lines: dict[str, list[int]] = {}
    axes = [ax for ax in figure.axes if ax.get_visible()]
    for ax in axes:
        arms = [c for c in ax.containers if not c.get_label().startswith("_")]
        bands = _arm_lines(ax)  # SAC's, across
        over_knobs = [c for c in arms if len(c.lines[0].get_xdata()) > 1]
        assert len(over_knobs) + len(bands) <= MAX_ARMS, ax.get_title()
        assert len(bands) == 2 and "min–max" in bands[0].get_label()
        assert bands[0].get_color() != bands[1].get_color()
        assert ax.get_ylim()[0] == 0
        assert ax.get_shared_y_axes().get_siblings(ax) == [ax]
        assert "marker:" in ax.get_ylabel() and "bar:" in ax.get_ylabel()
        styles = [str(c.lines[0].get_linestyle()) for c in arms if len(c.lines[0].get_xdata()) > 1]
        assert len(set(styles)) == len(styles)
        for c in arms:
            lines.setdefault(c.get_label().split(" (")[0], []).append(len(c.lines[0].get_xdata()))
        boxes = [t.get_window_extent(renderer) for t in ax.texts]
        for a, b in itertools.combinations(boxes, 2):
            assert _area(a, b) == 0, (ax.get_title(), a, b)
        frame = ax.get_window_extent(renderer)
        assert all(_area(b, frame) == b.width * b.height for b in boxes)
    assert len({ax.get_ylim() for ax in axes}) == 1  # the same limits, not a shared axis
    assert lines.pop("fgsf across λ") == [4]
    assert lines.pop("gaussian, matched to fgsf across λ") == [4]
    assert lines.pop("shrink-perturb across α, p") == [3]
    assert lines.pop("redo across τ") == [2]
    # fisher-sp's own selection is a line over (α, p), beside each other selection (a point).
    assert lines.pop("fisher-sp across α, p") == [2]
    assert lines.pop("fisher-sp, fsp=0.4,0.1,shuffled") == [1]
    assert lines.pop("fisher-sp, fsp=0.4,0.1,inverse") == [1]
    assert lines.pop("reset") == [1]
    assert lines == {}
    knobs = {t.get_text() for ax in axes for t in ax.texts}
    assert {"λ=5e-09", "λ=0.005", "α=0.8, p=0.2", "τ=0.025", "inverse", "shuffled"} <= knobs
    matplotlib.pyplot.close(figure)


def test_a_plugin_method_gets_a_dose_line_over_the_knob_its_record_names() -> None:
    # The docs' plugin (tests/plugins/toy_method.py) registers "shrink" with the knob
    # "shrink" (labelled "factor"): three factors make one line, as fgsf's λ do.
    importlib.import_module("plugins.toy_method")
    cells = [("default", "sac", "cartpole-balance", {})]
    cells += [(f"shrink={f}", "shrink", "cartpole-balance", {"shrink": f, "dose": (d, 10)})
              for f, d in ((0.9, 1e-3), (0.8, 4e-3), (0.7, 9e-3))]  # fmt: skip
    figure = _dose_plot(_study(cells), ["cartpole-balance"], "t")
    assert figure is not None
    (ax,) = [ax for ax in figure.axes if ax.get_visible()]
    (line,) = [c for c in ax.containers if not c.get_label().startswith("_")]
    assert line.get_label().startswith("shrink across factor")
    assert len(line.lines[0].get_xdata()) == 3
    assert {"factor=0.9", "factor=0.7"} <= {t.get_text() for t in ax.texts}
    matplotlib.pyplot.close(figure)


def test_a_dose_panel_of_one_point_has_no_dose_axis_and_starts_at_zero() -> None:
    """One FGSF setting against SAC (the 10^6 study's reading): no log axis of one value, the
    point's dose written beside it, the areas from 0, not cut to the gap between them."""
    groups = _study(
        [
            ("default", "sac", "cartpole-balance", {"area": 240.0}),
            ("default", "fgsf", "cartpole-balance", {"dose": (6.4e-5, 20), "area": 180.0}),
        ],
        seeds=2,
    )
    figure = _dose_plot(groups, ["cartpole-balance"], "t")
    assert figure is not None
    (ax,) = [ax for ax in figure.axes if ax.get_visible()]
    assert ax.get_xscale() == "linear" and list(ax.get_xticks()) == []
    assert "no dose axis" in ax.get_xlabel() and ax.get_ylim()[0] == 0
    assert [t.get_text() for t in ax.texts] == ["dose 6.4e-05 a scrub"]
    matplotlib.pyplot.close(figure)
