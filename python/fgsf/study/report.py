"""``fgsf report STUDY``: the thesis's tables from a study's run directories.

Written as ``report.md`` (for reading) and ``report.json`` (the same numbers, for scripts):

- final return per task × method: mean ± sample std over seeds, and min–max (§5.1.1); the
  final return of a run is its last evaluation;
- the final return and the area under the learning curve
  (:func:`fgsf.study.results.curve_area`, the mean evaluation return over training) over seeds
  (:func:`fgsf.study.intervals.seed_interval`): from 5 seeds the interquartile mean and its 95%
  percentile bootstrap interval (rliable's recipe), below 5 the mean and the seeds' range;
- comparisons: on each task, every arm against the study's reference arm (SAC of the same
  variant, else of the default one, or the group the study names), in final return and curve
  area: n, the difference of means, the exact one-sided permutation p, the probability of
  improvement, and the verdict by the project's one rule (:func:`fgsf.study.intervals.verdict`),
  a claim's own difference tested where the study names one;
- steps to 90% of final return: per run, the first evaluation reaching 0.9 × that run's final
  return, then mean ± std over seeds (runs whose final return is ≤ 0 have none); and steps to
  SAC's level, the first evaluation reaching 0.9 × the IQM final return of the task's SAC (of
  the same variant, else the default one), with how many runs reach it: a speed every method is
  measured against alike, where a curve still rising at the horizon reaches 90% of its own
  final return only at its end;
- the drops at resets (methods that reset after learning starts): per run, the mean over its
  resets of the return at the reset minus the first evaluation after it;
- the primacy-bias characterisation per task × method × network: the Savitzky–Golay phase
  analysis of each run's Tr(F) after learning starts, reset by reset
  (:func:`fgsf.rl.metrics.segment_phases`): in how many segments the two-phase pattern is present,
  and the peak step of those where it is; the peak Tr(F) of each network, its median over the
  run's last quarter, and the critic's peak over the actor's (§5.1.2);
- the update KL per network (§5.1.3, :func:`fgsf.study.results.update_kl`): each run's median
  after learning starts, and its 95th percentile over that median (the spikes);
- the dormant fractions (τ = 0.1 and 0.025) at a quarter, half, three quarters and the end of
  the run;
- the plasticity diagnostics at the end of the run, per network (:mod:`fgsf.rl.metrics`):
  effective and stable rank of the last hidden features, weight norm, distance from the
  weights last built, gradient norm;
- the dose (:mod:`fgsf.rl.dose`): per network, each run's mean dose per application and its
  number of applications, mean ± std over seeds, beside the curve area's IQM;
- the noise the weights keep, for the methods that add noise: per network, ‖θ‖ at the end
  beside the reference's, the Σ‖Δθ‖² the scrubs moved the weights in all
  (:func:`fgsf.study.results.moved_energy`), and the share of it still in ‖θ‖²: (‖θ‖² − the
  reference's mean ‖θ‖²) / Σ‖Δθ‖², per run (1: training undid none of it);
- each task's observation and action dimensions (thesis Table 4.1), from dm-control;
- the scrub diagnostics of the methods that add noise: per network, the mean fraction of
  weights at the law's bound, the median p90/p10 spread of the noise std, and the noise energy
  over the optimiser's (:func:`fgsf.rl.metrics.scrub_summary`), mean over seeds;
- the time overhead per method (§5.5): the cumulative update time (SAC update, Fisher and
  scrub: the thesis's measure) and the whole training loop's wall time, each with its ratio to
  SAC's on the same task and variant.

``report.json`` is strict JSON: a number that is not finite is ``null``.

Runs in progress are listed with their latest step and left out of every number.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fgsf.rl import provenance
from fgsf.rl.gym_env import PREFIX as GYM_PREFIX
from fgsf.rl.metrics import NETWORKS, scrub_summary, segment_phases
from fgsf.study.controls import is_control
from fgsf.study.intervals import (
    ALPHA,
    CONFIDENCE,
    EXACT_BOOTSTRAP_SEEDS,
    MIN_BOOTSTRAP,
    probability_of_improvement,
    seed_interval,
    verdict,
)
from fgsf.study.results import (
    LOST,
    Group,
    RunRecord,
    as_float,
    curve_area,
    dose_per_application,
    final_return,
    finite_after,
    first_above_first,
    first_return,
    group_runs,
    last_value,
    load_study_dir,
    moved_energy,
    reset_drops,
    steps_to_fraction,
    steps_to_return,
    update_kl,
)

__all__ = ["build_report", "write_report"]

FRACTIONS = (0.25, 0.5, 0.75, 1.0)  # of the run, for the dormant-fraction table
TAUS = {"0.1": "", "0.025": "_0025"}  # τ and its metrics.csv column suffix
# The plasticity columns (without their _critic / _actor suffix) and their names in the table.
PLASTICITY = {
    "erank": "effective rank",
    "srank": "stable rank",
    "weight_norm": "‖θ‖",
    "init_distance": "‖θ − θ₀‖",
    "grad_norm": "‖∇θ‖",
}
MAX_RETURN = 1000.0  # every DMC task's episode return is at most 1000 (1000 steps, reward ≤ 1)
SAC_LEVEL = 0.9  # of SAC's IQM final return: the target of "steps to SAC's level"


def _max_return(task: str) -> float:
    """A suite task's largest return; a Gymnasium task has none (NaN: not normalised)."""
    return math.nan if task.startswith(GYM_PREFIX) else MAX_RETURN


def _stats(values: list[float]) -> dict[str, float]:
    v = np.array([x for x in values if math.isfinite(x)], float)
    if not len(v):
        return {"n": 0, "mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan}
    return {
        "n": int(len(v)),
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
        "min": float(v.min()),
        "max": float(v.max()),
    }


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def _dormant_at(r: RunRecord, column: str, fraction: float) -> float:
    """The column's value at the last row at or before ``fraction`` of the run's steps."""
    steps = r.metrics["step"]
    at = steps <= fraction * r.config.steps
    return float(r.metrics[column][at][-1]) if at.any() else math.nan


def _peak_trace(r: RunRecord, net: str) -> float:
    """The largest Tr(F) of a network after learning starts (§5.1.2's peak)."""
    after = finite_after(r, r.metrics[f"trace_{net}"], r.config.learning_starts)
    return float(after.max()) if after.size else math.nan


def _late_trace(r: RunRecord, net: str) -> float:
    """The median Tr(F) of a network over the last quarter of the run (§5.1.2: where FGSF's
    trace is said to stay lower than SAC's)."""
    late = finite_after(r, r.metrics[f"trace_{net}"], 0.75 * r.config.steps)
    return float(np.median(late)) if late.size else math.nan


def _sac_level(groups: dict[Group, list[RunRecord]], rows: list[dict[str, Any]]) -> None:
    """Each row's ``sac_level``: the target (:data:`SAC_LEVEL` × the IQM final return of SAC on
    the row's task, in its variant where it has one, else in the default variant; the IQM from
    5 seeds, the mean below), the steps
    at which its runs first reach it (over the runs that do) and how many runs there are."""
    sac = {
        (r["variant"], r["task"]): r["final_return_interval"]["centre"]
        for r in rows
        if r["method"] == "sac"
    }
    for runs, row in zip(groups.values(), rows):
        key = (row["variant"], row["task"])
        target = SAC_LEVEL * sac.get(key, sac.get(("default", row["task"]), math.nan))
        steps = [steps_to_return(r, target) for r in runs] if target > 0 else []
        row["sac_level"] = {"target": target, "steps": _stats(steps), "of": len(runs)}


def _kept(groups: dict[Group, list[RunRecord]], rows: list[dict[str, Any]], ref: str) -> None:
    """Each row's ``weights`` as stats: ‖θ‖ of its runs and of its reference's
    (:func:`_reference_of`), Σ‖Δθ‖², and per run the share of it ‖θ‖² kept over the
    reference's mean ‖θ‖² (NaN without a reference or without applications)."""
    norm_sq = {
        g: {net: _mean(w["norm_sq"]) for net, w in row["weights"].items()}
        for g, row in zip(groups, rows, strict=True)
    }
    for g, row in zip(groups, rows, strict=True):
        other = _reference_of(g, groups, ref)
        for net, w in row["weights"].items():
            base = norm_sq[other][net] if other else math.nan
            kept = [(n - base) / m if m > 0 else math.nan for n, m in zip(w["norm_sq"], w["moved"])]
            row["weights"][net] = {
                "norm": _stats([math.sqrt(n) for n in w["norm_sq"]]),
                "reference_norm": math.sqrt(base) if base >= 0 else math.nan,
                "moved": _stats(w["moved"]),
                "kept": _stats(kept),
            }


def _dimensions(tasks: list[str]) -> dict[str, dict[str, int]]:
    """Each task's observation and action sizes, from its environment (thesis Table 4.1)."""
    from fgsf.rl.envs import make_env

    out = {}
    for task in tasks:
        env = make_env(task, 0)
        out[task] = {"obs_dim": env.obs_dim, "act_dim": env.act_dim}
    return out


def _primacy_of(runs: list[RunRecord]) -> dict[str, Any]:
    """Per network, the Tr(F) phases over the runs' segments (:func:`segment_phases`), the
    peak and late traces; and the critic's peak over the actor's."""
    phases = [segment_phases(r.metrics, r.config.learning_starts) for r in runs]
    primacy = {}
    for net in NETWORKS:
        segments = [p for run in phases for p in run[net]]
        present = [p for p in segments if p["present"]]
        primacy[net] = {
            "present": len(present),
            "of": len(segments),
            "peak_step": _stats([as_float(p["peak_step"]) for p in present]),
            "peak_trace": _stats([_peak_trace(r, net) for r in runs]),
            "late_trace": _stats([_late_trace(r, net) for r in runs]),
        }
    ratio = [_peak_trace(r, "critic") / _peak_trace(r, "actor") for r in runs]
    return {"primacy": primacy, "peak_trace_ratio": _stats(ratio)}


def _diagnostics_of(runs: list[RunRecord]) -> dict[str, Any]:
    """Per network: update KL, dormant fractions, scrub diagnostics, plasticity, dose and
    the weights' norms and moves."""
    update_kls = {net: [update_kl(r, net) for r in runs] for net in NETWORKS}
    scrubs = [scrub_summary(r.metrics) for r in runs]
    return {
        "update_kl": {
            net: {
                "median": _stats([median for median, _ in kls]),
                "spikes": _stats([spikes for _, spikes in kls]),
            }
            for net, kls in update_kls.items()
        },
        "dormant": {
            net: {
                tau: {
                    str(f): _stats([_dormant_at(r, f"dormant_{net}{suffix}", f) for r in runs])
                    for f in FRACTIONS
                }
                for tau, suffix in TAUS.items()
            }
            for net in NETWORKS
        },
        "scrub": {
            net: {k: _stats([s[net][k] for s in scrubs]) for k in ("capped", "spread", "energy")}
            for net in NETWORKS
        },
        "plasticity": {
            net: {k: _stats([last_value(r, f"{k}_{net}") for r in runs]) for k in PLASTICITY}
            for net in NETWORKS
        },
        "dose": {
            net: {
                "per_application": _stats([dose_per_application(r, net)[0] for r in runs]),
                "applications": _stats([float(dose_per_application(r, net)[1]) for r in runs]),
            }
            for net in NETWORKS
        },
        "weights": {
            net: {
                "norm_sq": [last_value(r, f"weight_norm_{net}") ** 2 for r in runs],
                "moved": [moved_energy(r, net) for r in runs],
            }
            for net in NETWORKS
        },
    }


def _times_of(runs: list[RunRecord]) -> dict[str, Any]:
    """The loop's wall time, the update time (SAC's updates, the Fisher and the scrub) and the
    Fisher and scrub's part, at each run's last row."""

    def last(r: RunRecord, *columns: str) -> float:
        return float(sum(r.metrics[c][-1] for c in columns))

    return {
        "time_total": _stats([last(r, "time_total") for r in runs]),
        "time_update": _stats([last(r, "time_update", "time_fisher", "time_scrub") for r in runs]),
        "time_fisher_scrub": _stats([last(r, "time_fisher", "time_scrub") for r in runs]),
    }


def _group_row(g: Group, runs: list[RunRecord]) -> dict[str, Any]:
    """Every number of one group of runs (an arm on a task) but those read against others."""
    return {
        "variant": g.variant,
        "task": g.task,
        "method": g.method,
        "seeds": sorted(r.config.seed for r in runs),
        "steps": int(max(r.config.steps for r in runs)),
        "final_return": _stats([final_return(r) for r in runs]),
        "final_return_normalised": _stats([final_return(r) / _max_return(g.task) for r in runs]),
        "final_return_interval": seed_interval([final_return(r) for r in runs]),
        "curve_area_interval": seed_interval([curve_area(r) for r in runs]),
        "steps_to_90": _stats([steps_to_fraction(r) for r in runs]),
        "above_first": {str(r.config.seed): first_above_first(r) for r in runs},
        "reset_drop": _stats([_mean(reset_drops(r)) for r in runs]),
        **_primacy_of(runs),
        **_diagnostics_of(runs),
        **_times_of(runs),
    }


def _ratios_to_sac(rows: list[dict[str, Any]]) -> None:
    """Each row's loop and update time over SAC's of its variant and task."""
    for measure, ratio_name in (
        ("time_total", "time_vs_sac"),
        ("time_update", "update_time_vs_sac"),
    ):
        sac = {(r["variant"], r["task"]): r[measure]["mean"] for r in rows if r["method"] == "sac"}
        for r in rows:
            base = sac.get((r["variant"], r["task"]), math.nan)
            r[ratio_name] = r[measure]["mean"] / base if base else math.nan


def build_report(root: Path, at: int | None = None, *, lost: bool = False) -> dict[str, Any]:
    """Every number of the report, from the run directories under ``root``; with ``at``, of
    every run as it stood at that step, and with ``lost`` also of the records the study kept
    of runs whose checkpoints were left behind (:func:`fgsf.study.results.load_study_dir`)."""
    records = load_study_dir(root, at, lost=lost)
    groups = group_runs(records)
    study_json = root / "study.json"
    study = json.loads(study_json.read_text()) if study_json.exists() else {"name": root.name}
    rows = [_group_row(g, runs) for g, runs in groups.items()]
    _sac_level(groups, rows)
    _kept(groups, rows, _reading(study)[0])
    _ratios_to_sac(rows)
    tasks = sorted({g.task for g in groups} | {r.config.task for r in records})
    report = {
        "study": study,
        "at": at,
        "tasks": tasks,
        "dimensions": _dimensions(tasks),
        "groups": rows,
        "comparisons": comparisons(groups, *_reading(study)),
        "in_progress": [
            {"run": _name(r), "step": r.last_step, "steps": r.config.steps}
            for r in records
            if not r.finished
        ],
        "finished_runs": sum(len(v) for v in groups.values()),
    }
    if lost:  # a report without lost records reads as it did before there were any
        report["lost"] = [
            {"run": _name(r), "record": r.lost.relative_to(root).as_posix()}
            for r in records
            if r.lost is not None
        ]
    if any(r.provenance for r in records):  # a study of runs before provenance: as it was
        report["provenance"] = _provenance(records)
    return report


METRICS = {"final_return": final_return, "curve_area": curve_area}


def _reference_of(g: Group, groups: dict[Group, list[RunRecord]], reference: str) -> Group | None:
    """The group ``g`` is read against: ``reference`` as VARIANT/METHOD, or a method of ``g``'s
    variant where it has one (and it is not ``g``), else of the default variant; None where
    there is none."""
    variant, _, method = reference.rpartition("/")
    candidates = [Group(variant, g.task, method)] if variant else [
        Group(g.variant, g.task, method), Group("default", g.task, method)
    ]  # fmt: skip
    return next((c for c in candidates if c in groups and c != g), None)


def _reading(study: dict[str, Any]) -> tuple[str, dict[str, float], list[tuple[str, str]]]:
    """The study's reference, claims and pairs compared beside them: its ``study.json``'s, or,
    for a built-in study recorded before it kept them (committed results), the built-in's."""
    from fgsf.study.spec import BUILTIN

    builtin = BUILTIN.get(str(study.get("name")))
    reference = study.get("reference") or (builtin.reference if builtin else "sac")
    claims = study.get("claims") or (builtin.claims if builtin else {})
    pairs = study.get("compare") or (builtin.compare if builtin else ())
    return str(reference), dict(claims), [(str(a), str(b)) for a, b in pairs]


def comparisons(
    groups: dict[Group, list[RunRecord]],
    reference: str,
    claims: dict[str, float],
    pairs: Sequence[tuple[str, str]] = (),
) -> list[dict[str, Any]]:
    """Every group against its reference (:func:`_reference_of`), then every control against
    the arm it controls (:mod:`fgsf.study.controls`), then each of ``pairs`` (VARIANT/METHOD
    of an arm and of what it is read against, on each task that has both), metric by metric,
    with the verdict of :func:`fgsf.study.intervals.verdict`; ``claims`` maps
    VARIANT/METHOD/METRIC to the difference over the reference a claim names."""
    read: list[tuple[Group, Group, bool]] = []  # (arm, what it is read against, claims apply)
    for g in groups:
        ref = _reference_of(g, groups, reference)
        if ref is not None:
            read.append((g, ref, True))
    for g, runs in groups.items():
        read += [
            (g, h, False)
            for h, others in groups.items()
            if h.task == g.task and h != g and is_control(runs[0].config, others[0].config)
        ]
    for arm, against in pairs:
        for task in dict.fromkeys(g.task for g in groups):
            a, b = _group(arm, task), _group(against, task)
            if a in groups and b in groups:
                read.append((a, b, False))
    out = []
    for g, ref, claimed in dict.fromkeys(read):
        # Whether the task can be read at this scale is the study's reference's to say (its
        # SAC has learned, or is primed), whatever the row is read against.
        scale = ref if claimed else (_reference_of(g, groups, reference) or ref)
        learned = _learned(groups[scale])
        out += _compared(groups[g], groups[ref], g, ref, claims if claimed else {}, learned)
    return out


def _learned(base: list[RunRecord]) -> bool:
    """Whether a reference's runs learned: their mean final return at least their mean first
    evaluation; a primed reference is not asked to (priming puts it below its start by design,
    and undoing that is what its arms are for)."""
    primed = any(r.config.prime_updates for r in base)
    return primed or _mean([final_return(r) for r in base]) >= _mean(
        [first_return(r) for r in base]
    )


def _group(name: str, task: str) -> Group:
    """The group ``name`` (VARIANT/METHOD, or METHOD of the default variant) on ``task``."""
    variant, _, method = name.rpartition("/")
    return Group(variant or "default", task, method)


def _compared(
    runs: list[RunRecord],
    base: list[RunRecord],
    g: Group,
    ref: Group,
    claims: dict[str, float],
    learned: bool,
) -> list[dict[str, Any]]:
    """``runs`` (group ``g``) against ``base`` (group ``ref``), a row per metric; ``learned``:
    whether the study's reference learned on this task (:func:`_learned`)."""
    out = []
    for metric, measure in METRICS.items():
        a, b = [measure(r) for r in runs], [measure(r) for r in base]
        claimed = claims.get(f"{g.variant}/{g.method}/{metric}")
        v = verdict(a, b, learned=learned, claimed=claimed)
        out.append(
            {
                "task": g.task,
                "arm": f"{g.variant}/{g.method}",
                "reference": f"{ref.variant}/{ref.method}",
                "metric": metric,
                "n": v.n,
                "m": v.m,
                "difference": v.difference,
                "p": v.p,
                "smallest_p": v.smallest_p,
                "improvement": probability_of_improvement(a, b),
                "reference_learned": learned,
                "claimed": claimed,
                "claim_p": v.claim_p,
                "verdict": v.kind,
                "text": v.text,
            }
        )
    return out


def _provenance(records: list[RunRecord]) -> dict[str, Any]:
    """How many runs each code version, build, library set, thread count and machine made a
    part of, and whether the study mixes them (a run resumed elsewhere counts under both); the
    runs that record nothing, and those made by code that differs from its commit."""
    counts: dict[str, dict[str, int]] = {kind: {} for kind in PROVENANCE_WORDS}
    for r in records:
        seen: dict[str, set[str]] = {kind: set() for kind in counts}
        for entry in r.provenance:
            for kind, value in provenance.signature(entry).items():
                seen[kind].add(value)
        for kind, values in seen.items():
            for v in values:
                counts[kind][v] = counts[kind].get(v, 0) + 1
    unrecorded = [_name(r) for r in records if not r.provenance]
    mixed = [kind for kind, c in counts.items() if len(c) > 1]
    return {
        **{kind: dict(sorted(c.items())) for kind, c in counts.items()},
        "runs": len(records),
        "unrecorded": unrecorded,
        "dirty": [_name(r) for r in records if any(map(provenance.dirty, r.provenance))],
        "mixed": mixed + (["unrecorded"] if unrecorded else []),
    }


PROVENANCE_WORDS = {
    "code": "version of the code",
    "build": "build of the Rust extension",
    "python": "Python",
    "libraries": "set of libraries",
    "threads": "torch thread count",
    "machine": "machine",
}


def _name(r: RunRecord) -> str:
    return f"{r.variant}/{r.config.task}/{r.config.method}/seed{r.config.seed}"


def _pm(s: dict[str, float], digits: int = 1, *, spread: bool = True) -> str:
    if not s["n"]:
        return "–"
    text = f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"
    return text + (f" ({s['min']:.{digits}f}–{s['max']:.{digits}f})" if spread else "")


def _interval(s: dict[str, Any]) -> str:
    return "–" if not s["n"] else f"{s['centre']:.1f} [{s['low']:.1f}, {s['high']:.1f}]"


def _improvement(c: dict[str, Any]) -> str:
    """P(arm > ref): with its interval from MIN_BOOTSTRAP seeds an arm, below that the point
    value and the seeds it is over (an interval over 3 v 3 is the range of a few atoms)."""
    s = c["improvement"]
    if math.isnan(s["p"]):
        return "–"
    if min(c["n"], c["m"]) < MIN_BOOTSTRAP:
        return f"{s['p']:.2f} ({c['n']} v {c['m']})"
    return f"{s['p']:.2f} [{s['low']:.2f}, {s['high']:.2f}]"


def _steps(s: dict[str, float]) -> str:
    if not s["n"]:
        return "–"
    return f"{s['mean']:,.0f} ± {s['std']:,.0f} (n={s['n']})"


def _reached(level: dict[str, Any]) -> str:
    s, target = level["steps"], level["target"]
    if not target > 0:
        return "–"
    if not s["n"]:
        return f"none of {level['of']} reach {target:.0f}"
    return f"{s['mean']:,.0f} ± {s['std']:,.0f} ({s['n']} of {level['of']} reach {target:.0f})"


def _by_seed(steps: dict[str, float]) -> str:
    def one(x: float) -> str:
        return "never" if math.isinf(x) else "–" if math.isnan(x) else f"{x:,.0f}"

    ordered = sorted(steps.items(), key=lambda kv: int(kv[0]))
    return "; ".join(f"{seed}: {one(x)}" for seed, x in ordered)


def _sci(s: dict[str, float]) -> str:
    return "–" if not s["n"] else f"{s['mean']:.3g} ± {s['std']:.2g}"


def _ratio(x: float, digits: int = 3) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def _percent(s: dict[str, float]) -> dict[str, float]:
    return {k: (v * 100 if k != "n" else v) for k, v in s.items()}


def _strict(value: Any) -> Any:
    """``value`` with every float that is not finite replaced by None (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(row) + " |" for row in rows),
        "",
    ]


def comparison_table(comparisons: list[dict[str, Any]]) -> list[str]:
    """The table of :func:`comparisons`, a row each: the report's, and a README block's."""
    header = ["task", "arm", "reference", "metric", "n", "difference", "p", "smallest p"]
    return _table(
        [*header, "P(arm > ref)", "verdict"],
        [
            [
                c["task"],
                c["arm"],
                c["reference"],
                c["metric"].replace("_", " "),
                f"{c['n']} v {c['m']}",
                f"{c['difference']:+.1f}",
                f"{c['p']:.3g}",
                f"{c['smallest_p']:.3g}",
                _improvement(c),
                c["text"],
            ]
            for c in comparisons
        ],
    )


class _Lead:
    """The columns every table of the report starts with: the variant (where the study has
    several), the task, the method and the seeds."""

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        self.several = len({r["variant"] for r in rows}) > 1
        self.header = (["variant"] if self.several else []) + ["task", "method", "seeds"]

    def __call__(self, r: dict[str, Any]) -> list[str]:
        head = [r["variant"]] if self.several else []
        return head + [r["task"], r["method"], str(len(r["seeds"]))]


Section = Callable[[dict[str, Any], _Lead], list[str]]


def _preamble(report: dict[str, Any], lead: _Lead) -> list[str]:
    """The title, what the runs are, and the caveats of how they were made."""
    study, rows, at = report["study"], report["groups"], report.get("at")
    title = f"# Study `{study.get('name', '?')}`: {', '.join(report['tasks'])}"
    out = [title + (f", read at step {at:,}" if at else ""), ""]
    if study.get("description"):
        out += [study["description"], ""]
    out += [
        f"{report['finished_runs']} finished runs; {len(report['in_progress'])} in progress "
        "(left out of every number below). Generated by `fgsf report` from the run directories.",
        "",
    ]
    if at:
        out += [
            f"Every run as it stood at step {at:,} (`fgsf report --at {at}`): its rows up to it, "
            "read as a run of that many steps; a run counts as finished once it has reached it.",
            "",
        ]
    if report.get("lost"):
        out += [
            f"{len(report['lost'])} of them read from the records the study keeps in `lost/` "
            "(`fgsf report --lost`): what a run logged before its checkpoints stayed on a machine "
            "the study left, as far as it got, cut at this step like any run; "
            + "; ".join(f"{p['run']} from `{p['record']}`" for p in report["lost"])
            + ".",
            "",
        ]
    out += _provenance_warnings(report.get("provenance"))
    fewest_seeds = min((len(r["seeds"]) for r in rows), default=0)
    fewest_steps = min((r["steps"] for r in rows), default=0)
    if rows and (fewest_seeds < 5 or fewest_steps < 100_000):
        out += [
            f"**Caveat:** as few as {fewest_seeds} seeds and {fewest_steps:,} steps per run "
            "(the thesis: 5 seeds, 10⁶ steps). Differences smaller than the seed-to-seed "
            "spread below say nothing, and without priming the primacy bias builds up over "
            "hundreds of thousands of steps.",
            "",
        ]
    return out


def _provenance_warnings(made: dict[str, Any] | None) -> list[str]:
    """Where the runs were made by more than one version, or by uncommitted code."""
    out: list[str] = []
    if made and made["mixed"]:
        words = [f"more than one {PROVENANCE_WORDS[k]}" for k in made["mixed"] if k != "unrecorded"]
        if made["unrecorded"]:
            words.append(
                f"{len(made['unrecorded'])} runs that record nothing of what made them "
                f"({', '.join(made['unrecorded'])})"
            )
        out += [f"**Mixed provenance:** {'; '.join(words)} (see Provenance below).", ""]
    if made and made["dirty"]:
        which = (
            f"all {len(made['dirty'])} runs"
            if len(made["dirty"]) == made["runs"]
            else f"{len(made['dirty'])} runs ({', '.join(made['dirty'])})"
        )
        out += [
            f"**Uncommitted code:** {which} were made by code with changes not committed, "
            "which the commit they record does not give back (see Provenance below).",
            "",
        ]
    return out


def _final_return(report: dict[str, Any], lead: _Lead) -> list[str]:
    rows = report["groups"]
    means: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        means.setdefault((r["variant"], r["task"]), []).append(r["final_return"]["mean"])

    def final(r: dict[str, Any]) -> str:
        others = sorted(means[(r["variant"], r["task"])], reverse=True)
        unique_best = len(others) > 1 and r["final_return"]["mean"] == others[0] > others[1]
        return f"**{_pm(r['final_return'])}**" if unique_best else _pm(r["final_return"])

    out = [
        "## Final return",
        "",
        "Last evaluation of each run (mean return over its evaluation episodes); mean ± sample "
        "std over seeds, (min–max); and the same as a fraction of the task's maximum return "
        "of 1000 (Fig. 5.1). Bold: the best mean on the task."
        + (
            " A Gymnasium task has no maximum (–)."
            if any(r["task"].startswith(GYM_PREFIX) for r in rows)
            else ""
        ),
        "",
    ]
    return out + _table(
        [*lead.header, "final return", "normalised"],
        [lead(r) + [final(r), _pm(r["final_return_normalised"], 3, spread=False)] for r in rows],
    )


def _intervals(report: dict[str, Any], lead: _Lead) -> list[str]:
    out = [
        "## Intervals over seeds",
        "",
        "The final return and the area under the learning curve (the mean evaluation return "
        f"over training) over seeds: from {MIN_BOOTSTRAP} seeds the interquartile mean with its "
        f"{CONFIDENCE:.0%} percentile bootstrap interval (exact, over every resample of the "
        f"seeds, up to {EXACT_BOOTSTRAP_SEEDS} seeds; Agarwal et al. 2021), marked *IQM*; "
        f"below {MIN_BOOTSTRAP} the mean and the seeds' range, marked "
        "*range* (there a bootstrap interval is the range). Whether two arms differ is read in "
        "Comparisons below, not from these.",
        "",
    ]
    return out + _table(
        [*lead.header, "final return", "curve area", "interval"],
        [
            lead(r)
            + [_interval(r["final_return_interval"]), _interval(r["curve_area_interval"])]
            + [
                "IQM [95% CI]"
                if r["final_return_interval"]["interval"] == "bootstrap"
                else "mean [range]"
            ]  # fmt: skip
            for r in report["groups"]
        ],
    )


def _comparisons(report: dict[str, Any], lead: _Lead) -> list[str]:
    if not report["comparisons"]:
        return []
    out = [
        "## Comparisons",
        "",
        "Each arm against its reference on the same task: the difference of means, the "
        "one-sided p of an exact permutation test over the seeds (in the direction of the "
        "difference), the smallest p those seeds allow, the probability of improvement "
        "P(arm > reference) over pairs of runs (with its 95% bootstrap interval from "
        f"{MIN_BOOTSTRAP} seeds an arm; below, the point value and its seeds), and the "
        f"verdict by one rule (fgsf.study.intervals): *differs* only where p ≤ {ALPHA}; "
        "*cannot be told* otherwise; *cannot be told at this scale* where the reference's "
        "final return is below its first evaluation (unless it is primed, which puts it "
        "there by design); a claim's own difference is tested where the study names one.",
        "",
    ]
    return out + comparison_table(report["comparisons"])


def _steps_to(report: dict[str, Any], lead: _Lead) -> list[str]:
    out = [
        "## Steps to 90% of final return, and to SAC's level",
        "",
        "First evaluation step at which a run reached 90% of its own final return; mean ± std "
        "over seeds with a positive final return (n). A curve still rising at the horizon "
        "reaches it only at its end, so the second column measures every method alike: the "
        f"first evaluation reaching {SAC_LEVEL:.0%} of SAC's IQM final return on the task (the "
        "target), mean ± std over the runs that reach it, and how many do. The last column "
        "is each seed's first evaluation above its first one (*never*: the run has not left "
        "where the untrained policy stands).",
        "",
    ]
    return out + _table(
        [*lead.header, "steps to 90% of final", "steps to SAC's level", "above its first, by seed"],
        [
            lead(r)
            + [_steps(r["steps_to_90"]), _reached(r["sac_level"]), _by_seed(r["above_first"])]
            for r in report["groups"]
        ],
    )


def _reset_drops(report: dict[str, Any], lead: _Lead) -> list[str]:
    dropped = [r for r in report["groups"] if r["reset_drop"]["n"]]
    if not dropped:
        return []
    out = [
        "## Drops at resets",
        "",
        "Per run, the mean over its resets after learning starts of the evaluation return at "
        "the reset minus the first evaluation after it (§5.1.1's drops); mean ± std over "
        "seeds, (min–max).",
        "",
    ]
    return out + _table([*lead.header, "drop"], [lead(r) + [_pm(r["reset_drop"])] for r in dropped])


def _primacy(report: dict[str, Any], lead: _Lead) -> list[str]:
    rows = report["groups"]
    out = [
        "## Primacy-bias characterisation",
        "",
        "Savitzky–Golay analysis of log10 Tr(F) (fgsf.rl.metrics.phase_analysis) on the rows after "
        "learning starts, and for runs with resets on each stretch between resets apart: "
        "*present* in k of n such segments when the trace rises into a peak and falls ≥ 0.1 "
        "decade after it; the peak step of those segments (mean ± std, – where none); the "
        "largest Tr(F) after learning starts (§5.1.2) and the median over the run's last "
        "quarter (late: where it settles), mean ± std over seeds.",
        "",
    ]
    out += _table(
        [*lead.header, "network", "present", "peak step", "peak Tr(F)", "late Tr(F)"],
        [
            lead(r)
            + [net, f"{p['present']}/{p['of']}", _steps(p["peak_step"])]
            + [_sci(p["peak_trace"]), _sci(p["late_trace"])]
            for r in rows
            for net, p in r["primacy"].items()
        ],
    )
    out += [
        "Peak Tr(F) of the critic over the actor's, per seed (§5.1.2 reads the critic's as "
        "the larger), mean ± std:",
        "",
    ]
    return out + _table(
        [*lead.header, "critic / actor"], [lead(r) + [_pm(r["peak_trace_ratio"], 2)] for r in rows]
    )


def _update_kl(report: dict[str, Any], lead: _Lead) -> list[str]:
    out = [
        "## Update KL",
        "",
        "KL between Gaussian fits of each layer's weights just before and just after an "
        "optimiser step, summed over layers (§5.1.3's local delta; the method's own change is "
        "not in it), on the rows after learning starts: each run's median, and its 95th "
        "percentile over that median (how far the spikes rise: 1 for a flat trace); mean ± std "
        "over seeds.",
        "",
    ]
    return out + _table(
        [*lead.header, "network", "median", "p95 / median"],
        [
            lead(r) + [net, _sci(kl["median"]), _pm(kl["spikes"], 2, spread=False)]
            for r in report["groups"]
            for net, kl in r["update_kl"].items()
        ],
    )


def _dormant(report: dict[str, Any], lead: _Lead) -> list[str]:
    out = [
        "## Dormant neurons",
        "",
        "τ-dormant fraction of the hidden neurons (Sokar et al. 2023) at the last row at or "
        "before each fraction of the run, in %, mean ± std over seeds.",
        "",
    ]
    return out + _table(
        [*lead.header, "network", "τ", *(f"{f:.0%} of the run" for f in FRACTIONS)],
        [
            lead(r)
            + [
                net,
                tau,
                *(
                    _pm(_percent(r["dormant"][net][tau][str(f)]), 1, spread=False)
                    for f in FRACTIONS
                ),
            ]
            for r in report["groups"]
            for net in ("critic", "actor")
            for tau in TAUS
        ],
    )


def _plasticity(report: dict[str, Any], lead: _Lead) -> list[str]:
    measured = [r for r in report["groups"] if r["plasticity"]["critic"]["erank"]["n"]]
    if not measured:
        return []
    out = [
        "## Plasticity",
        "",
        "At the run's last metrics row, per network: the effective rank (Roy & Vetterli) "
        "and stable rank of the last hidden layer's features on the probe, the weight norm, "
        "the distance from the weights last built (at the start or by a reset), and the "
        "norm of the loss gradient at the row's update; mean ± std over seeds.",
        "",
    ]
    return out + _table(
        [*lead.header, "network", *PLASTICITY.values()],
        [
            lead(r) + [net, *(_sci(r["plasticity"][net][k]) for k in PLASTICITY)]
            for r in measured
            for net in NETWORKS
        ],
    )


def _dose(report: dict[str, Any], lead: _Lead) -> list[str]:
    dosed = [
        r
        for r in report["groups"]
        if any(r["dose"][net]["per_application"]["n"] for net in NETWORKS)
    ]
    if not dosed:
        return []
    out = [
        "## Dose",
        "",
        "How far the method moved the weights (fgsf.rl.dose): per network, each run's mean "
        "of Σ‖Δθ‖² / ‖θ‖² over its applications (scrubs, shrinks, recyclings, resets), and "
        "their number; mean ± std over seeds, beside the curve area (as in Intervals).",
        "",
    ]
    return out + _table(
        [*lead.header, "critic dose", "actor dose", "applications", "curve area"],
        [
            lead(r)
            + [
                _sci(r["dose"]["critic"]["per_application"]),
                _sci(r["dose"]["actor"]["per_application"]),
                f"{r['dose']['critic']['applications']['mean']:.0f}",
                _interval(r["curve_area_interval"]),
            ]
            for r in dosed
        ],
    )


def _tasks(report: dict[str, Any], lead: _Lead) -> list[str]:
    out = [
        "## Tasks",
        "",
        "Observation and action dimensions (thesis Table 4.1), from "
        + (
            "their environments."
            if any(t.startswith(GYM_PREFIX) for t in report["dimensions"])
            else "dm-control."
        ),
        "",
    ]
    return out + _table(
        ["task", "observation", "action"],
        [[t, str(d["obs_dim"]), str(d["act_dim"])] for t, d in report["dimensions"].items()],
    )


def _noisy(report: dict[str, Any]) -> list[dict[str, Any]]:
    """The groups whose method adds noise (its scrub diagnostics recorded)."""
    return [r for r in report["groups"] if any(r["scrub"][net]["capped"]["n"] for net in NETWORKS)]


def _scrub(report: dict[str, Any], lead: _Lead) -> list[str]:
    noisy = _noisy(report)
    if not noisy:
        return []
    out = [
        "## Scrub diagnostics",
        "",
        "Over the metrics rows after learning starts, per network: the fraction of weights "
        "whose noise std is the largest the law allows (the cap or the floor; 1 for "
        "isotropic noise, whose one std is its bound), the p90/p10 spread of the per-weight "
        "std (1: isotropic), and the noise energy Σ‖noise‖² over the optimiser's Σ‖Δθ‖²; "
        "mean ± std over seeds.",
        "",
    ]
    return out + _table(
        [*lead.header, "network", "at bound", "std p90/p10", "energy / steps"],
        [
            lead(r)
            + [
                net,
                _pm(r["scrub"][net]["capped"], 3, spread=False),
                _pm(r["scrub"][net]["spread"], 2, spread=False),
                _pm(r["scrub"][net]["energy"], 1, spread=False),
            ]
            for r in noisy
            for net in ("critic", "actor")
            if r["scrub"][net]["capped"]["n"]
        ],
    )


def _noise_kept(report: dict[str, Any], lead: _Lead) -> list[str]:
    noisy = _noisy(report)
    if not noisy:
        return []
    out = [
        "## The noise the weights keep",
        "",
        "Noise that training does not undo stays in the weights: per network, ‖θ‖ at the "
        "last row (mean ± std over seeds) beside the reference's mean, the squared distance "
        "the method's scrubs moved the weights in all (Σ‖Δθ‖², from each row's doses and "
        "‖θ‖), and the share of it still in ‖θ‖², (‖θ‖² − the reference's mean ‖θ‖²) / "
        "Σ‖Δθ‖² per run: about 1 where none of the noise was undone, 0 where all of it "
        "was (mean ± std, and min–max).",
        "",
    ]
    return out + _table(
        [*lead.header, "network", "‖θ‖", "reference's ‖θ‖", "Σ‖Δθ‖²", "kept"],
        [
            lead(r)
            + [
                net,
                _pm(r["weights"][net]["norm"], 1, spread=False),
                _ratio(r["weights"][net]["reference_norm"], 1),
                _sci(r["weights"][net]["moved"]),
                _pm(r["weights"][net]["kept"], 2),
            ]
            for r in noisy
            for net in ("critic", "actor")
            if r["weights"][net]["moved"]["n"]
        ],
    )


def _time(report: dict[str, Any], lead: _Lead) -> list[str]:
    rows = report["groups"]
    out = [
        "## Time overhead",
        "",
        "The cumulative update time (SAC updates, the Fisher and the scrub: the thesis's "
        "§5.5 measure) and the wall time of the whole training loop (also environment, "
        "evaluation, diagnostics), in seconds, mean ± std over seeds; each with its ratio to "
        "SAC on the same task; and the part spent on the Fisher and the scrub.",
        "",
    ]
    out += _table(
        [*lead.header, "update time (s)", "× SAC", "loop time (s)", "× SAC", "Fisher + scrub (s)"],
        [
            lead(r)
            + [
                _pm(r["time_update"], 0, spread=False),
                _ratio(r["update_time_vs_sac"]),
                _pm(r["time_total"], 0, spread=False),
                _ratio(r["time_vs_sac"]),
                _pm(r["time_fisher_scrub"], 1, spread=False),
            ]
            for r in rows
        ],
    )
    per_method: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        for measure in ("update_time_vs_sac", "time_vs_sac"):
            if math.isfinite(r[measure]):
                per_method.setdefault(r["method"], {}).setdefault(measure, []).append(r[measure])
    out += ["Per method, over tasks" + (" and variants" if lead.several else "") + ":", ""]
    return out + _table(
        ["method", "update time × SAC (mean, range)", "loop time × SAC (mean, range)"],
        [
            [
                m,
                *(
                    f"{np.mean(v[k]):.3f} ({min(v[k]):.3f}–{max(v[k]):.3f})" if k in v else "–"
                    for k in ("update_time_vs_sac", "time_vs_sac")
                ),
            ]
            for m, v in per_method.items()
        ],
    )


def _provenance_table(report: dict[str, Any], lead: _Lead) -> list[str]:
    made = report.get("provenance")
    if not made:
        return []
    out = ["## Provenance", "", "What made the runs (`provenance.json` in each):", ""]
    return out + _table(
        ["", "runs"],
        [
            [f"{PROVENANCE_WORDS[kind]}: {value}", str(n)]
            for kind in PROVENANCE_WORDS
            for value, n in made[kind].items()
        ]
        + (
            [[f"no provenance recorded: {', '.join(none)}", str(len(none))]]
            if (none := made["unrecorded"])
            else []
        ),
    )


def _in_progress(report: dict[str, Any], lead: _Lead) -> list[str]:
    if not report["in_progress"]:
        return []
    return ["## In progress", ""] + _table(
        ["run", "logged step", "steps"],
        [[p["run"], f"{p['step']:,}", f"{p['steps']:,}"] for p in report["in_progress"]],
    )


# The report's sections, in order: each renders its lines from the report (none where it has
# nothing to show).
SECTIONS: tuple[Section, ...] = (
    _preamble,
    _final_return,
    _intervals,
    _comparisons,
    _steps_to,
    _reset_drops,
    _primacy,
    _update_kl,
    _dormant,
    _plasticity,
    _dose,
    _tasks,
    _scrub,
    _noise_kept,
    _time,
    _provenance_table,
    _in_progress,
)


def render(report: dict[str, Any]) -> str:
    """``report.md``: each of :data:`SECTIONS` in turn."""
    lead = _Lead(report["groups"])
    return "\n".join(line for section in SECTIONS for line in section(report, lead))


def write_report(root: Path, at: int | None = None, *, lost: bool = False) -> Path:
    """Writes ``report.md`` and ``report.json`` into ``root`` (with ``at``, ``report_at_N.md``
    and ``.json``, beside the full report; with ``lost`` too, into ``root/lost``, beside the
    records it read); returns the Markdown path."""
    report = build_report(root, at, lost=lost)
    name = "report" if at is None else f"report_at_{at}"
    folder = root / LOST if lost else root
    (folder / f"{name}.json").write_text(json.dumps(_strict(report), indent=1, allow_nan=False))
    path = folder / f"{name}.md"
    path.write_text(render(report))
    return path
