"""``fgsf report STUDY``: the thesis's tables from a study's run directories.

Written as ``report.md`` (for reading) and ``report.json`` (the same numbers, for scripts):

- final return per task × method: mean ± sample std over seeds, and min–max (§5.1.1); the
  final return of a run is its last evaluation;
- steps to 90% of final return: per run, the first evaluation reaching 0.9 × that run's final
  return, then mean ± std over seeds (runs whose final return is ≤ 0 have none);
- the primacy-bias characterisation per task × method × network: the Savitzky–Golay phase
  analysis of each run's Tr(F) (:func:`fgsf.metrics.phase_analysis`): in how many seeds the
  two-phase pattern is present, and the peak step;
- the scrub diagnostics of the methods that add noise: per network, the mean fraction of
  weights at the law's bound, the median p90/p10 spread of the noise std, and the noise energy
  over the optimiser's (:func:`fgsf.metrics.scrub_summary`), mean over seeds;
- the time overhead per method (§5.5): mean wall time of the training loop, and its ratio to
  SAC's on the same task and variant.

Runs in progress are listed with their latest step and left out of every number.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from fgsf.metrics import phase_analysis, scrub_summary
from fgsf.results import RunRecord, final_return, group_runs, load_study_dir, steps_to_fraction

__all__ = ["build_report", "write_report"]


def _stats(values: list[float]) -> dict[str, float]:
    v = np.array([x for x in values if math.isfinite(x)], float)
    if not len(v):
        return {"n": 0, "mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan}
    return {"n": int(len(v)), "mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max())}


def build_report(root: Path) -> dict[str, Any]:
    """Every number of the report, from the run directories under ``root``."""
    records = load_study_dir(root)
    groups = group_runs(records)
    rows: list[dict[str, Any]] = []
    for g, runs in groups.items():
        phases = {net: [phase_analysis(r.metrics["step"], r.metrics[f"trace_{net}"]) for r in runs]
                  for net in ("critic", "actor")}
        scrubs = [scrub_summary(r.metrics) for r in runs]
        rows.append({
            "variant": g.variant, "task": g.task, "method": g.method,
            "seeds": sorted(r.config.seed for r in runs),
            "final_return": _stats([final_return(r) for r in runs]),
            "steps_to_90": _stats([steps_to_fraction(r) for r in runs]),
            "primacy": {net: {"present": sum(bool(p["present"]) for p in ps), "of": len(ps),
                              "peak_step": _stats([_float(p["peak_step"]) for p in ps])}
                        for net, ps in phases.items()},
            "scrub": {net: {k: _stats([s[net][k] for s in scrubs]) for k in ("capped", "spread", "energy")}
                      for net in ("critic", "actor")},
            "time_total": _stats([float(r.metrics["time_total"][-1]) for r in runs]),
            "time_fisher_scrub": _stats([float(r.metrics["time_fisher"][-1] + r.metrics["time_scrub"][-1])
                                         for r in runs]),
        })
    sac_time = {(r["variant"], r["task"]): r["time_total"]["mean"] for r in rows if r["method"] == "sac"}
    for r in rows:
        base = sac_time.get((r["variant"], r["task"]), math.nan)
        r["time_vs_sac"] = r["time_total"]["mean"] / base if base else math.nan
    study = root / "study.json"
    return {
        "study": json.loads(study.read_text()) if study.exists() else {"name": root.name},
        "groups": rows,
        "in_progress": [{"run": _name(r), "step": r.last_step, "steps": r.config.steps}
                        for r in records if not r.finished],
        "finished_runs": sum(len(v) for v in groups.values()),
    }


def _float(value: object) -> float:
    return math.nan if value is None else float(value)  # type: ignore[arg-type]


def _name(r: RunRecord) -> str:
    return f"{r.variant}/{r.config.task}/{r.config.method}/seed{r.config.seed}"


def _pm(s: dict[str, float], digits: int = 1, *, spread: bool = True) -> str:
    if not s["n"]:
        return "–"
    text = f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"
    return text + (f" ({s['min']:.{digits}f}–{s['max']:.{digits}f})" if spread else "")


def _steps(s: dict[str, float]) -> str:
    if not s["n"]:
        return "–"
    return f"{s['mean']:,.0f} ± {s['std']:,.0f} (n={s['n']})"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(row) + " |" for row in rows), ""]


def render(report: dict[str, Any]) -> str:
    study, rows = report["study"], report["groups"]
    variants = sorted({r["variant"] for r in rows})
    several = len(variants) > 1
    lead = (["variant"] if several else []) + ["task", "method", "seeds"]

    def key(r: dict[str, Any]) -> list[str]:
        return ([r["variant"]] if several else []) + [r["task"], r["method"], str(len(r["seeds"]))]

    means: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        means.setdefault((r["variant"], r["task"]), []).append(r["final_return"]["mean"])

    def final(r: dict[str, Any]) -> str:
        others = sorted(means[(r["variant"], r["task"])], reverse=True)
        unique_best = len(others) > 1 and r["final_return"]["mean"] == others[0] > others[1]
        return f"**{_pm(r['final_return'])}**" if unique_best else _pm(r["final_return"])

    out = [f"# Study `{study.get('name', '?')}`", ""]
    if study.get("description"):
        out += [study["description"], ""]
    out += [f"{report['finished_runs']} finished runs; {len(report['in_progress'])} in progress "
            "(left out of every number below). Generated by `fgsf report` from the run directories.", ""]
    out += ["## Final return", "",
            "Last evaluation of each run (mean return over its evaluation episodes); mean ± sample "
            "std over seeds, (min–max). Bold: the best mean on the task.", ""]
    out += _table([*lead, "final return"], [key(r) + [final(r)] for r in rows])
    out += ["## Steps to 90% of final return", "",
            "First evaluation step at which a run reached 90% of its own final return; mean ± std "
            "over seeds with a positive final return (n).", ""]
    out += _table([*lead, "steps"], [key(r) + [_steps(r["steps_to_90"])] for r in rows])
    out += ["## Primacy-bias characterisation", "",
            "Savitzky–Golay analysis of log10 Tr(F) per run (fgsf.metrics.phase_analysis): "
            "*present* when the trace rises into a peak and falls ≥ 0.1 decade after it; peak step "
            "mean ± std over seeds.", ""]
    out += _table([*lead, "network", "present", "peak step"], [
        key(r) + [net, f"{p['present']}/{p['of']}", _steps(p["peak_step"])]
        for r in rows for net, p in r["primacy"].items()])
    noisy = [r for r in rows if any(r["scrub"][net]["capped"]["n"] for net in ("critic", "actor"))]
    if noisy:
        out += ["## Scrub diagnostics", "",
                "Over the metrics rows after learning starts, per network: the fraction of weights "
                "whose noise std is the largest the law allows (the cap or the floor), the p90/p10 "
                "spread of the per-weight std (1: isotropic), and the noise energy Σ‖noise‖² over "
                "the optimiser's Σ‖Δθ‖²; mean ± std over seeds.", ""]
        out += _table([*lead, "network", "at bound", "std p90/p10", "energy / steps"], [
            key(r) + [net, _pm(r["scrub"][net]["capped"], 3, spread=False),
                      _pm(r["scrub"][net]["spread"], 2, spread=False),
                      _pm(r["scrub"][net]["energy"], 1, spread=False)]
            for r in noisy for net in ("critic", "actor") if r["scrub"][net]["capped"]["n"]])
    out += ["## Time overhead", "",
            "Wall time of the training loop (env, updates, Fisher, scrub, evaluation, diagnostics) "
            "in seconds, mean ± std over seeds; its ratio to SAC on the same task; and the part "
            "spent on the Fisher and the scrub.", ""]
    out += _table([*lead, "time (s)", "× SAC", "Fisher + scrub (s)"], [
        key(r) + [_pm(r["time_total"], 0, spread=False),
                  "–" if math.isnan(r["time_vs_sac"]) else f"{r['time_vs_sac']:.3f}",
                  _pm(r["time_fisher_scrub"], 1, spread=False)] for r in rows])
    per_method: dict[str, list[float]] = {}
    for r in rows:
        if math.isfinite(r["time_vs_sac"]):
            per_method.setdefault(r["method"], []).append(r["time_vs_sac"])
    out += ["Per method, over tasks" + (" and variants" if several else "") + ":", ""]
    out += _table(["method", "× SAC (mean over tasks)", "range"], [
        [m, f"{np.mean(v):.3f}", f"{min(v):.3f}–{max(v):.3f}"] for m, v in per_method.items()])
    if report["in_progress"]:
        out += ["## In progress", ""]
        out += _table(["run", "logged step", "steps"],
                      [[p["run"], f"{p['step']:,}", f"{p['steps']:,}"] for p in report["in_progress"]])
    return "\n".join(out)


def write_report(root: Path) -> Path:
    """Writes ``report.md`` and ``report.json`` into ``root``; returns the Markdown path."""
    report = build_report(root)
    (root / "report.json").write_text(json.dumps(report, indent=1, allow_nan=True))
    path = root / "report.md"
    path.write_text(render(report))
    return path
