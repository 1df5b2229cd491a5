"""The thesis's diagnostics and the run's metrics log.

- Tr(F) of critic and actor (see :meth:`fgsf.rl.sac.SAC.fisher`), and after the run its
  Savitzky–Golay derivative and phase boundary (:func:`phase_analysis`), on the rows after
  learning starts, reset by reset (:func:`segment_phases`).
- τ-dormant fraction (Sokar et al. 2023): neuron i of a hidden layer scores
  E|h_i| / mean_k E|h_k| on a probe batch drawn afresh from the replay buffer at each row and
  is dormant when the score is ≤ τ; the fraction counts dormant neurons over all hidden layers.
- Update magnitude: Σ over nn.Linear layers of KL(N(μ₀, σ₀²) ‖ N(μ₁, σ₁²)) between Gaussian
  fits of the layer's weights and biases before and after one optimiser step (the row's last
  update); and the policy KL, the mean over the probe states of KL(π_prev(·|s) ‖ π_now(·|s))
  between the pre-tanh Gaussians of the previous row's actor and the current one.
- Plasticity (Plasticine's set, Lewandowski et al.): on the same probe, the effective rank
  exp(H(σ / Σσ)) (Roy & Vetterli 2007) and the stable rank Σσ² / σ₁² of the last hidden layer's
  features (the twin critics' mean over their two heads); each network's weight norm ‖θ‖, its
  L2 distance ‖θ − θ₀‖ from the weights it was last built with (at the start or by a reset),
  and the norm of its loss gradient at the row's logged update.
- Dose (:mod:`fgsf.rl.dose`): how far the method's applications moved each network's weights.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = [
    "COLUMNS",
    "COLUMN_HELP",
    "SCRUB_HELP",
    "SCRUB_COLUMNS",
    "NETWORKS",
    "MetricsLog",
    "dormant_fraction",
    "gaussian_kl",
    "layer_gaussians",
    "phase_analysis",
    "phase_window",
    "policy_kl",
    "read_metrics",
    "relu_outputs",
    "savgol_fit",
    "scrub_summary",
    "segment_phases",
    "training_rows",
    "training_segments",
    "weight_kl",
]

NETWORKS = ("critic", "actor")  # the agent's networks, in the order their columns take


def _per_network(name: str, meaning: str) -> dict[str, str]:
    return {name.format(net=net): meaning.format(net=net) for net in NETWORKS}


# What every run records, first in its metrics.csv in this order, with its meaning (the docs'
# metrics page is made from it); a method's own values (Intervention.metrics, documented in its
# Method record's ``columns``) follow, in the order they were first recorded.
COLUMN_HELP: dict[str, str] = {
    "step": "environment steps so far",
    "updates": "SAC updates so far (priming updates included)",
    "priming": "1 on the rows written during priming, else 0",
    "episode_return": "return of the last finished training episode (NaN before the first)",
    "eval_return": "mean return of the last evaluation: --eval-episodes episodes with the mean "
    "action, every --eval-every steps",
    **_per_network(
        "trace_{net}", "Tr(F) of the {net} (the critic's of kind --fisher) on a fresh batch"
    ),
    **_per_network(
        "dormant_{net}",
        "τ-dormant fraction of the {net}'s hidden units at τ = 0.1 (Sokar et al. 2023) on the "
        "row's probe: unit i scores E|h_i| / mean_k E|h_k| and is dormant when the score ≤ τ",
    ),
    **_per_network("dormant_{net}_0025", "the same at τ = 0.025"),
    **_per_network(
        "kl_{net}",
        "update magnitude: Σ over linear layers of KL(N(μ₀, σ₀²) ‖ N(μ₁, σ₁²)) between "
        "Gaussian fits of the {net}'s weights and biases just before and just after the "
        "optimiser step of the row's last update (not the method's change); NaN before learning",
    ),
    "policy_kl": "mean over the probe of KL(π_prev ‖ π_now) between the pre-tanh Gaussians of "
    "the previous row's actor and the current one",
    **_per_network(
        "erank_{net}",
        "effective rank exp(H(σ / Σσ)) (Roy & Vetterli 2007) of the {net}'s last hidden "
        "features on the probe (the twin critics' mean)",
    ),
    **_per_network("srank_{net}", "stable rank Σσ² / σ₁² of the same features"),
    **_per_network("weight_norm_{net}", "‖θ‖ of the {net}'s weights"),
    **_per_network(
        "init_distance_{net}",
        "‖θ − θ₀‖: the {net}'s distance from the weights it was last built with (at the start "
        "or by a reset)",
    ),
    **_per_network(
        "grad_norm_{net}", "‖∇θ loss‖ of the {net} at the row's last update; NaN before learning"
    ),
    **_per_network(
        "dose_{net}",
        "mean dose Σ‖Δθ‖² / ‖θ‖² of the method's applications to the {net} since the previous "
        "row (fgsf.rl.dose; NaN when none)",
    ),
    **_per_network("dose_total_{net}", "the sum of those doses over the run so far"),
    **_per_network(
        "applied_{net}", "the number of applications to the {net} so far (scrubs, resets, …)"
    ),
    "alpha": "SAC temperature",
    "critic_loss": "mean critic loss of the updates since the previous row",
    "actor_loss": "mean actor loss of the updates since the previous row",
    "time_env": "cumulative wall seconds: environment steps and action selection",
    "time_update": "cumulative wall seconds: SAC updates",
    "time_fisher": "cumulative wall seconds: the Fisher's extra backward",
    "time_scrub": "cumulative wall seconds: the method (scrub, noise, reset, recycling) with "
    "the dose meter's copy of the weights around it, which every method pays (SAC too)",
    "time_eval": "cumulative wall seconds: evaluation",
    "time_diagnostics": "cumulative wall seconds: these diagnostics",
    "time_total": "cumulative wall seconds: the sum of the time_ columns",
    "resets": "agent rebuilds so far (a reset)",
}
COLUMNS = tuple(COLUMN_HELP)
# The noise methods' figures of their last scrub and noise energy (fgsf.rl.methods.noise).
SCRUB_HELP: dict[str, str] = {
    **_per_network(
        "scrub_capped_{net}",
        "fraction of the {net}'s weights whose noise std, at the last scrub, was the largest "
        "the law allows (the cap, or the relative law's floor); NaN before the first scrub",
    ),
    **{
        col: meaning
        for q in ("p10", "p50", "p90")
        for col, meaning in _per_network(
            f"scrub_std_{q}_{{net}}",
            f"the {q} quantile of the {{net}}'s per-weight noise std at the last scrub (to 4.4%)",
        ).items()
    },
    **_per_network(
        "scrub_energy_{net}",
        "the noise energy Σ std² added to the {net} since the previous row over the "
        "optimiser steps' Σ‖Δθ‖² over the same updates",
    ),
}
SCRUB_COLUMNS = tuple(SCRUB_HELP)
TIME_COLUMNS = tuple(c for c in COLUMNS if c.startswith("time_"))


@torch.no_grad()
def relu_outputs(module: nn.Module, *inputs: torch.Tensor) -> list[torch.Tensor]:
    """The output of every ``nn.ReLU`` in ``module`` on one forward pass, in call order."""
    outputs: list[torch.Tensor] = []
    handles = [
        m.register_forward_hook(lambda _m, _i, out: outputs.append(out))
        for m in module.modules()
        if isinstance(m, nn.ReLU)
    ]
    try:
        module(*inputs)
    finally:
        for h in handles:
            h.remove()
    return outputs


def last_hidden(module: nn.Module, outputs: list[torch.Tensor]) -> list[torch.Tensor]:
    """The last hidden layer's features of each ``nn.Sequential`` in ``module`` (a twin critic
    has two), picked from its :func:`relu_outputs` ``outputs``."""
    counts = [
        sum(isinstance(m, nn.ReLU) for m in seq)
        for seq in module.modules()
        if isinstance(seq, nn.Sequential)
    ]
    ends = np.cumsum(counts)
    assert ends[-1] == len(outputs), "outputs are not this module's ReLU outputs"
    return [outputs[end - 1] for end in ends]


@torch.no_grad()
def feature_ranks(features: torch.Tensor) -> tuple[float, float]:
    """``(effective rank, stable rank)`` of a ``[batch, units]`` feature matrix: exp of the
    entropy of its normalised singular values (Roy & Vetterli 2007), and Σσ² / σ₁²; both are
    0 for all-zero features."""
    sigma = torch.linalg.svdvals(features.double())
    total = sigma.sum()
    if total <= 0:
        return 0.0, 0.0
    p = sigma / total
    entropy = -(p * torch.log(p.clamp_min(1e-300))).sum()
    return float(entropy.exp()), float(sigma.square().sum() / sigma[0].square())


def dormant_fraction(activations: list[torch.Tensor], tau: float) -> float:
    """Fraction of τ-dormant neurons over the layers given as ``[batch, neurons]`` activations."""
    dormant = total = 0
    for h in activations:
        score = h.abs().mean(0)
        mean = score.mean()
        score = score / mean if mean > 0 else torch.zeros_like(score)
        dormant += int((score <= tau).sum())
        total += score.numel()
    return dormant / total if total else math.nan


@torch.no_grad()
def layer_gaussians(module: nn.Module) -> torch.Tensor:
    """``[layers, 2]``: mean and variance of each nn.Linear's weights and bias, in float64."""
    rows = []
    for m in module.modules():
        if isinstance(m, nn.Linear):
            w = torch.cat([p.reshape(-1) for p in m.parameters()]).double()
            rows.append(torch.stack([w.mean(), w.var(unbiased=False)]))
    return torch.stack(rows)


def gaussian_kl(
    mean0: torch.Tensor, var0: torch.Tensor, mean1: torch.Tensor, var1: torch.Tensor
) -> torch.Tensor:
    """KL(N(mean0, var0) ‖ N(mean1, var1)), elementwise."""
    return 0.5 * (torch.log(var1 / var0) + (var0 + (mean0 - mean1).square()) / var1 - 1.0)


def weight_kl(before: torch.Tensor, after: torch.Tensor) -> float:
    """Σ over layers of the KL between two :func:`layer_gaussians` snapshots."""
    return float(gaussian_kl(before[:, 0], before[:, 1], after[:, 0], after[:, 1]).sum())


def policy_kl(
    before: tuple[torch.Tensor, torch.Tensor], after: tuple[torch.Tensor, torch.Tensor]
) -> float:
    """Mean over states of KL(π_before ‖ π_after), diagonal Gaussians as (mean, log_std)."""
    (m0, s0), (m1, s1) = before, after
    return float(
        gaussian_kl(m0.double(), (2 * s0.double()).exp(), m1.double(), (2 * s1.double()).exp())
        .sum(-1)
        .mean()
    )


# The Savitzky–Golay window as a share of a trace's points (the thesis gives none). It must be
# short beside the memorisation phase, "an initial rapid increase" (§4.1): at 10^5 steps on
# cheetah-run and quadruped-walk the rise takes 6–13 of 95 rows, and the 51-point window used
# before fitted one parabola through it and missed the pattern in 4 of 6 SAC runs.
WINDOW_SHARE = 0.1
MAX_WINDOW = 51


def phase_window(points: int, order: int = 2) -> int:
    """The default filter window for a trace of ``points`` points: an odd number just above
    :data:`WINDOW_SHARE` of them (``2 round(share · points / 2) + 1``: 11 for 95 points), at
    least ``order + 3`` and at most :data:`MAX_WINDOW`."""
    return min(MAX_WINDOW, max(order + 3, 2 * round(WINDOW_SHARE * points / 2) + 1))


def phase_analysis(
    steps: np.ndarray,
    trace: np.ndarray,
    *,
    window: int | None = None,
    order: int = 2,
    margin: float = 0.1,
) -> dict[str, object]:
    """The primacy-bias signature of one Tr(F) curve (thesis §4.1).

    ``log10 Tr(F)`` is smoothed by a Savitzky–Golay filter (``window`` log points, by default
    :func:`phase_window`'s, or the largest odd number of points available; polynomial
    ``order``), which also gives ΔTr(F), its derivative per step. The peak is the maximum of
    the smoothed curve; the phase boundary is where the derivative turns from positive to
    negative at the peak. The primacy bias is *present* when the curve rises into the peak and
    then falls by at least ``margin`` decades (0.1: a 21% drop) by the end, with the peak not
    within the last half window.
    """
    result: dict[str, object] = {"order": order, "margin_decades": margin}
    fit = savgol_fit(steps, trace, window=window, order=order)
    if fit is None:
        points = int(np.sum(np.isfinite(trace) & (np.asarray(trace) > 0)))
        w = _odd_window(window, points, order)
        return {
            **result,
            "window": w,
            "points": points,
            "present": False,
            "peak_step": None,
            "reason": "too few finite points",
        }
    steps, _, smooth, slope, w = fit
    result.update(window=w, points=int(len(steps)))
    peak = int(np.argmax(smooth))
    rise, fall = smooth[peak] - smooth[0], smooth[peak] - smooth[-1]
    present = bool(rise >= margin and fall >= margin and peak < len(smooth) - w // 2)
    # The phase boundary: where ΔTr(F) turns negative for good (None while it ends positive).
    rising = np.flatnonzero(slope > 0)
    boundary = (
        None if not len(rising) or rising[-1] == len(slope) - 1 else float(steps[rising[-1] + 1])
    )
    return {
        **result,
        "present": present,
        "peak_step": float(steps[peak]),
        "boundary_step": boundary,
        "peak_trace": float(10 ** smooth[peak]),
        "rise_decades": float(rise),
        "fall_decades": float(fall),
        "max_slope_per_step": float(slope.max()),
        "min_slope_per_step": float(slope.min()),
    }


def _odd_window(window: int | None, points: int, order: int) -> int:
    """``window`` (or :func:`phase_window`'s), cut to the largest odd number of ``points``."""
    w = phase_window(points, order) if window is None else window
    return min(w, points if points % 2 else points - 1)


def savgol_fit(
    steps: np.ndarray, trace: np.ndarray, *, window: int | None = None, order: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int] | None:
    """The finite positive points of a trace as ``(steps, log10 trace, smoothed, slope per
    step, window)`` from a Savitzky–Golay filter of ``window`` points (by default
    :func:`phase_window`'s; at most the largest odd number available) and ``order``; None when
    there are too few points for the filter."""
    from scipy.signal import savgol_filter

    ok = np.isfinite(trace) & (np.asarray(trace) > 0)
    steps, log_trace = np.asarray(steps, float)[ok], np.log10(np.asarray(trace, float)[ok])
    w = _odd_window(window, len(log_trace), order)
    if w <= order + 1:
        return None
    spacing = float(np.median(np.diff(steps))) if len(steps) > 1 else 1.0
    smooth = savgol_filter(log_trace, w, order)
    slope = savgol_filter(log_trace, w, order, deriv=1, delta=spacing)
    return steps, log_trace, smooth, slope, w


def training_segments(data: dict[str, np.ndarray], learning_starts: int) -> list[np.ndarray]:
    """Row masks of a run's training segments: the rows after learning starts, cut at each
    reset (a reset at step s follows the row of step s, so the next row opens a segment).

    The phase analysis runs on each apart: the random warm-up has no learning to memorise
    with, and a reset starts the two phases over.
    """
    steps = np.asarray(data["step"])
    resets = np.asarray(data.get("resets", np.zeros_like(steps)))
    learning = steps > learning_starts
    return [learning & (resets == k) for k in np.unique(resets[learning])]


def segment_phases(
    data: dict[str, np.ndarray], learning_starts: int
) -> dict[str, list[dict[str, object]]]:
    """:func:`phase_analysis` of each network's trace in each :func:`training_segments`."""
    segments = training_segments(data, learning_starts)
    return {
        net: [
            {
                **phase_analysis(data["step"][m], data[f"trace_{net}"][m]),
                "first_step": float(data["step"][m][0]),
            }
            for m in segments
        ]
        for net in ("critic", "actor")
    }


def training_rows(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows of ordinary training: priming rows (``priming`` = 1, all at one step) left out,
    as every curve and summary over environment steps takes them."""
    if "priming" not in data:
        return data
    keep = data["priming"] == 0
    return {k: v[keep] for k, v in data.items()}


def scrub_summary(data: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per network, the scrub diagnostics over the rows after learning starts (rows with a
    critic loss): mean fraction at the bound, median p90/p10 spread of the std, mean energy
    ratio. NaN where the run logged none (methods without noise, runs from before the columns).
    """
    learning = np.isfinite(data["critic_loss"]) if "critic_loss" in data else np.zeros(0, bool)

    def over_rows(values: np.ndarray, reduce: Callable[[np.ndarray], Any]) -> float:
        v = values[learning]
        v = v[np.isfinite(v)]
        return float(reduce(v)) if v.size else math.nan

    out = {}
    for net in ("critic", "actor"):
        if f"scrub_capped_{net}" not in data:
            out[net] = dict.fromkeys(("capped", "spread", "energy"), math.nan)
            continue
        with np.errstate(divide="ignore", invalid="ignore"):  # noise of std 0 has no spread
            spread = data[f"scrub_std_p90_{net}"] / data[f"scrub_std_p10_{net}"]
        out[net] = {
            "capped": over_rows(data[f"scrub_capped_{net}"], np.mean),
            "spread": over_rows(spread, np.median),
            "energy": over_rows(data[f"scrub_energy_{net}"], np.mean),
        }
    return out


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """``metrics.csv`` as one float array per column (empty arrays before the first row)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    header = path.read_text().split("\n", 1)[0].split(",")
    return {c: np.array([float(r[c]) for r in rows]) for c in header}


class MetricsLog:
    """``metrics.csv``, an open schema: each row is whatever values were recorded (by name) for
    it, its columns :data:`COLUMNS` first, then every other name in the order first recorded;
    and TensorBoard events under the same names.

    A name first recorded after some rows rewrites the file (atomically: a temporary file
    renamed into place) with the new column, NaN in the earlier rows; a name not recorded in a
    row is NaN there. So a run resumed by a version that records other values stays readable
    by :func:`read_metrics`. ``rows`` is the metrics position a checkpoint records; reopening at
    a position drops any rows written after it, so a resumed run writes exactly what an
    uninterrupted one would.
    """

    def __init__(self, run_dir: Path, *, rows: int = 0, tensorboard: bool = True) -> None:
        self.path = run_dir / "metrics.csv"
        self.columns: tuple[str, ...] = COLUMNS
        kept: list[str] = []
        if rows and self.path.exists():
            lines = self.path.read_text().splitlines(keepends=True)
            self.columns = tuple(lines[0].rstrip("\n").split(","))
            kept = lines[1 : rows + 1]
            if len(kept) != rows:
                raise ValueError(
                    f"{self.path} has {len(kept)} rows but the checkpoint expects {rows}"
                )
        self._rewrite(kept)
        self.rows = rows
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            first_step = int(kept[-1].split(",", 1)[0]) + 1 if kept else 0
            self._tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=first_step or None)

    def _rewrite(self, lines: list[str], extra: int = 0) -> None:
        """The file anew: the header, then ``lines`` with ``extra`` NaN cells appended."""
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        pad = ",nan" * extra
        with tmp.open("w", newline="") as f:
            f.write(",".join(self.columns) + "\n")
            f.writelines(line.rstrip("\n") + pad + "\n" for line in lines)
        os.replace(tmp, self.path)
        self._file = self.path.open("a", newline="")
        self._csv = csv.writer(self._file, lineterminator="\n")  # LF, as the header: not csv's CRLF

    def write(self, row: dict[str, float]) -> None:
        missing = [c for c in COLUMNS if c not in row]
        if missing:
            raise KeyError(f"metrics row lacks {missing}")
        new = [c for c in row if c not in self.columns]
        if new:
            self._file.close()
            lines = self.path.read_text().splitlines(keepends=True)[1:]
            self.columns = (*self.columns, *new)
            self._rewrite(lines, extra=len(new))
        self._csv.writerow([_fmt(row.get(c, math.nan)) for c in self.columns])
        self._file.flush()
        self.rows += 1
        if self._tb is not None:
            step = int(row["step"])
            for c, value in row.items():
                if c not in ("step", "updates") and math.isfinite(value):
                    self._tb.add_scalar(_tb_name(c), value, step)

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def _fmt(value: float) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def _tb_name(column: str) -> str:
    """Namespaced, stable TensorBoard keys: train/, eval/, fisher/, plasticity/, scrub/, time/."""
    if column.startswith("time_"):
        return f"time/{column[5:]}"
    if column.startswith(("trace_", "kl_", "policy_kl")):
        return f"fisher/{column}" if column.startswith("trace_") else f"plasticity/{column}"
    if column.startswith("dormant"):
        return f"plasticity/{column}"
    if column.startswith("scrub_"):
        return f"scrub/{column[6:]}"
    if column == "eval_return":
        return "eval/return"
    return f"train/{column}"
