"""The forgetting strength λ over a run: constant, or following the Fisher-trace phases.

The thesis reads its λ off the Tr(F) curve (§5.3.1, chapter 6): *rapid oscillations of the
trace call for a smaller λ; too little decline after the memorisation peak calls for a larger
one*, and names an adaptive λ as future work. :class:`AdaptiveLambda` makes that reading
online, from the trace of the Fisher each scrub uses (the critic's; the actor's when only the
actor is scrubbed), in log10 units as the offline phase analysis
(:func:`fgsf.rl.metrics.phase_analysis`):

- it keeps the last ``window`` (51) values and fits them with the same Savitzky–Golay filter
  (order 2); the *oscillation* is the RMS of the trace about that fit, in decades;
- the *peak* is the highest smoothed value seen (a new one must beat it by ``margin / 4``, so
  noise on a plateau does not keep moving it); the phase boundary is passed once the trace
  rose at least ``margin`` (0.1 decade) into the peak and the peak is two windows old — long
  enough for a real decline to show;
- every half window (so a change shows in the trace before the next decision) λ is
  divided by ``factor`` (2) if the oscillation exceeds ``oscillation`` (0.15 decade, ±41%);
  else, past a confirmed peak, multiplied by ``factor`` while the smoothed trace lies less than
  ``margin`` below the peak; else left alone. λ stays within [λ₀/100, 100·λ₀].
"""

from __future__ import annotations

import math
from collections import deque
from typing import TypedDict

import numpy as np

__all__ = ["AdaptiveLambda", "ConstantLambda", "make_schedule"]


class ScheduleState(TypedDict, total=False):
    """A schedule's checkpointed state (the constant one keeps ``lam`` only)."""

    lam: float
    history: list[float]
    seen: int
    start: float | None
    peak: float
    peak_at: int
    last: dict[str, float]


class ConstantLambda:
    """λ fixed at its configured value."""

    def __init__(self, lam: float) -> None:
        self.lam = lam

    def observe(self, trace: float) -> None:
        """Takes the trace of one scrub's Fisher (unused)."""

    def state_dict(self) -> ScheduleState:
        return {"lam": self.lam}

    def load_state_dict(self, state: ScheduleState) -> None:
        self.lam = float(state["lam"])


class AdaptiveLambda(ConstantLambda):
    """The rule in the module docstring; ``observe`` after every scrub, read ``lam`` before."""

    def __init__(
        self,
        lam: float,
        *,
        window: int = 51,
        order: int = 2,
        margin: float = 0.1,
        oscillation: float = 0.15,
        factor: float = 2.0,
        span: float = 100.0,
    ) -> None:
        super().__init__(lam)
        if window < order + 3 or window % 2 == 0:
            raise ValueError(f"window must be odd and > order + 2, got {window}")
        self.lam0, self.window, self.order, self.margin = lam, window, order, margin
        self.osc_limit, self.factor, self.span = oscillation, factor, span
        self.history: deque[float] = deque(maxlen=window)
        self.seen = 0  # traces observed
        self.start: float | None = None  # smoothed level of the first full window
        self.peak, self.peak_at = -math.inf, 0
        self.last = {"oscillation": math.nan, "slope": math.nan, "below_peak": math.nan}

    def observe(self, trace: float) -> None:
        if not (math.isfinite(trace) and trace > 0):
            return  # an empty batch or a diverged trace says nothing about the phase
        self.history.append(math.log10(trace))
        self.seen += 1
        if len(self.history) == self.window and self.seen % (self.window // 2) == 0:
            self._decide()

    def _decide(self) -> None:
        from scipy.signal import savgol_filter

        y = np.array(self.history)
        smooth = savgol_filter(y, self.window, self.order)
        slope = savgol_filter(y, self.window, self.order, deriv=1)[-1]
        oscillation = float(np.sqrt(np.mean((y - smooth) ** 2)))
        if self.start is None:
            self.start = float(smooth[0])
        top = int(np.argmax(smooth))
        if smooth[top] > self.peak + self.margin / 4:
            self.peak, self.peak_at = float(smooth[top]), self.seen - self.window + 1 + top
        confirmed = (
            self.seen - self.peak_at >= 2 * self.window and self.peak - self.start >= self.margin
        )
        below = self.peak - float(smooth[-1])
        self.last = {"oscillation": oscillation, "slope": float(slope), "below_peak": below}
        if oscillation > self.osc_limit:
            self.lam /= self.factor
        elif confirmed and below < self.margin:
            self.lam *= self.factor
        self.lam = min(max(self.lam, self.lam0 / self.span), self.lam0 * self.span)

    def state_dict(self) -> ScheduleState:
        return {
            "lam": self.lam,
            "history": list(self.history),
            "seen": self.seen,
            "start": self.start,
            "peak": self.peak,
            "peak_at": self.peak_at,
            "last": dict(self.last),
        }

    def load_state_dict(self, state: ScheduleState) -> None:
        self.lam = float(state["lam"])
        self.history = deque(state["history"], maxlen=self.window)
        self.seen, self.start = int(state["seen"]), state["start"]
        self.peak, self.peak_at = float(state["peak"]), int(state["peak_at"])
        self.last = dict(state["last"])


def make_schedule(kind: str, lam: float) -> ConstantLambda:
    if kind == "adaptive":
        return AdaptiveLambda(lam)
    if kind == "constant":
        return ConstantLambda(lam)
    raise ValueError(f"lam schedule must be constant or adaptive, got {kind!r}")
