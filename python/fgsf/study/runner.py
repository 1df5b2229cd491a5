"""Executing a study: every run is one ``fgsf train`` process, on local workers or as Ray tasks.

The run directory is the source of truth. Before anything starts, each run is inspected: done
(``summary.json`` reached the study's steps), resumable (a checkpoint exists: ``--resume``),
or new. A directory left without a checkpoint (killed in its first minutes) holds nothing
that a fresh start would not rewrite identically, so it is cleared and started again. A
directory whose configuration differs from the study's is an error before any run starts.

Each attempt appends its output to ``STUDY/logs/RUN.log``; a failed attempt is recorded in
``STUDY/failures.jsonl`` and retried (resuming where it can) up to ``retries`` times while
the other runs go on. Ctrl-C (or SIGTERM) sends SIGINT to every running ``fgsf train``, which
checkpoints its current step and exits; rerunning the study command continues from there.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol

from fgsf.rl import checkpoint, layout
from fgsf.rl.config import TrainConfig, to_flags
from fgsf.rl.process import PARENT_ENV
from fgsf.study.spec import Run, identity

__all__ = [
    "Outcome",
    "RunState",
    "StudyInterrupted",
    "execute",
    "inspect",
    "run_study",
    "usable_cpus",
]


class StudyInterrupted(Exception):
    """Ctrl-C or SIGTERM: running runs were checkpointed; rerun the command to continue."""


@dataclass(frozen=True)
class RunState:
    status: str  # "done", "resumable" or "new"
    step: int  # environment steps already trained (as of the last checkpoint or the summary)


@dataclass(frozen=True)
class Outcome:
    run: str
    returncode: int
    interrupted: bool
    error: str
    seconds: float

    @property
    def ok(self) -> bool:
        return self.returncode == 0


def usable_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def inspect(run: Run) -> RunState:
    """Where ``run`` stands on disk; ``ValueError`` when its directory holds a different run."""
    path = run.dir / layout.CONFIG
    if not path.exists():
        return RunState("new", 0)
    try:
        existing = TrainConfig.from_json(path.read_text())
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: unreadable run config ({e}); move the directory away") from None
    want, have = identity(run.config), identity(existing)
    differ = sorted(k for k in want if want[k] != have.get(k))
    if differ:
        detail = ", ".join(f"{k}: on disk {have.get(k)!r}, study {want[k]!r}" for k in differ)
        raise ValueError(
            f"{run.dir} holds a different run ({detail}); use another --out or "
            "move the directory away"
        )
    if existing.steps > run.config.steps:
        raise ValueError(
            f"{run.dir} was trained for {existing.steps} steps, more than the study's "
            f"{run.config.steps}"
        )
    steps = layout.summary_steps(run.dir)
    if steps is not None and steps >= run.config.steps:
        return RunState("done", steps)
    if checkpoint.has_checkpoint(run.dir):
        return RunState("resumable", checkpoint.latest_step(run.dir))
    return RunState("new", 0)


def latest_step(run: Run) -> int:
    """The last logged step of a running run (from ``metrics.csv``; 0 before the first row)."""
    try:
        with (run.dir / "metrics.csv").open("rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            last = f.read().splitlines()[-1].split(b",", 1)[0]
        return int(last)
    except (OSError, IndexError, ValueError):
        return 0


def _command(run: Run) -> list[str]:
    state = inspect(run)
    base = [sys.executable, "-m", "fgsf.cli", "train"]
    if state.status == "resumable":
        return [*base, "--resume", str(run.dir), "--steps", str(run.config.steps)]
    if run.dir.exists():
        shutil.rmtree(run.dir)  # no checkpoint: nothing a fresh start would not rewrite
    return [*base, *to_flags(run.config)]


def _error_of(log: Path, start: int) -> str:
    """The attempt's ``fgsf train: error`` line, else its last non-empty line."""
    with log.open("rb") as f:
        f.seek(start)
        lines = [ln.strip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("fgsf train: error")]
    return (errors or lines or ["(no output)"])[-1][:500]


def execute(run: Run, log: Path, threads: int, stop: threading.Event | None = None) -> Outcome:
    """Runs (or resumes) ``run`` to its steps in a child process; blocks until it exits.

    The child gets its own session so that a terminal's Ctrl-C reaches it only through us,
    once: on ``stop`` (local workers) or ``KeyboardInterrupt`` (``ray.cancel``) it is sent
    SIGINT and waited for while it checkpoints. Should this process die outright, the child
    gets SIGTERM from the kernel (``FGSF_PARENT_PID``, see ``fgsf.cli``) and checkpoints too.
    """
    t0 = time.monotonic()
    try:
        return _execute(run, log, threads, stop, t0)
    except Exception as e:
        return Outcome(run.name, -1, False, f"{type(e).__name__}: {e}", time.monotonic() - t0)


def _execute(run: Run, log: Path, threads: int, stop: threading.Event | None, t0: float) -> Outcome:
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "RAYON_NUM_THREADS": str(threads),
        PARENT_ENV: str(os.getpid()),
    }
    with log.open("ab") as out:
        start = out.tell()
        argv = _command(run)
        out.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n".encode())
        out.flush()
        proc = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
    interrupted = False
    while True:
        try:
            rc = proc.wait(timeout=0.5)
            break
        except subprocess.TimeoutExpired:
            if stop is not None and stop.is_set() and not interrupted:
                proc.send_signal(signal.SIGINT)
                interrupted = True
        except KeyboardInterrupt:
            if not interrupted:
                proc.send_signal(signal.SIGINT)
                interrupted = True
    error = _error_of(log, start) if rc else ""
    return Outcome(run.name, rc, interrupted, error, time.monotonic() - t0)


class Backend(Protocol):
    slots: int

    def submit(self, run: Run, log: Path) -> Any: ...

    def wait(self, timeout: float) -> list[tuple[Any, Outcome]]: ...

    def interrupt(self) -> list[tuple[Any, Outcome]]: ...

    def close(self) -> None: ...


class LocalBackend:
    """``workers`` threads, each driving one ``fgsf train`` process at a time."""

    def __init__(self, workers: int, threads: int) -> None:
        self.slots, self.threads = workers, threads
        self.pool = cf.ThreadPoolExecutor(workers, thread_name_prefix="fgsf-study")
        self.stop = threading.Event()
        self.pending: set[cf.Future[Outcome]] = set()

    def submit(self, run: Run, log: Path) -> cf.Future[Outcome]:
        future = self.pool.submit(execute, run, log, self.threads, self.stop)
        self.pending.add(future)
        return future

    def wait(self, timeout: float) -> list[tuple[Any, Outcome]]:
        done, self.pending = cf.wait(self.pending, timeout, return_when=cf.FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def interrupt(self) -> list[tuple[Any, Outcome]]:
        self.stop.set()
        finished = [(f, f.result()) for f in self.pending]
        self.pending = set()
        return finished

    def close(self) -> None:
        self.pool.shutdown(wait=True)


class RayBackend:
    """Each run is one Ray task with ``cpus``/``gpus`` resources; at most as many in flight as
    the cluster has room for, so the display's "running" means running.

    Without ``address`` a private Ray instance is started on this machine, listening on the
    loopback interface only, and shut down at the end. The study directory must be a path
    every node of a cluster sees (shared storage): the runs write there.
    """

    def __init__(self, address: str | None, cpus: float, gpus: float, threads: int) -> None:
        if not address:
            # Ray's switch for a single-machine instance: every server binds to 127.0.0.1 (read
            # when ray is first imported; checked below in case it was imported before).
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
        except ModuleNotFoundError:
            raise ValueError(
                "--backend ray needs Ray, which is not installed: "
                "pip install 'fgsf[ray]' (or run with --backend local)"
            ) from None

        self.ray, self.started = ray, not ray.is_initialized()
        if address:
            ray.init(address=address, log_to_driver=False)
        elif self.started:
            ray.init(num_cpus=usable_cpus(), include_dashboard=False, log_to_driver=False)
            exposed = {n["NodeManagerAddress"] for n in ray.nodes()} - {"127.0.0.1"}
            if exposed:
                ray.shutdown()
                raise RuntimeError(
                    f"the private Ray instance would listen on {sorted(exposed)}, not "
                    "loopback only; set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before "
                    "importing ray"
                )
        total = ray.cluster_resources()
        room = [
            total.get("CPU", 0) / cpus if cpus else float("inf"),
            total.get("GPU", 0) / gpus if gpus else float("inf"),
        ]
        if min(room) < 1:
            ray.shutdown() if self.started else None
            raise ValueError(
                f"the Ray cluster ({total.get('CPU', 0):g} CPUs, {total.get('GPU', 0):g} "
                f"GPUs) cannot fit one run of {cpus:g} CPUs and {gpus:g} GPUs"
            )
        self.slots = int(min(room))
        self.task = ray.remote(execute).options(num_cpus=cpus, num_gpus=gpus, max_retries=0)
        self.threads = threads
        self.pending: list[Any] = []

    def submit(self, run: Run, log: Path) -> Any:
        ref = self.task.remote(run, log, self.threads)
        self.pending.append(ref)
        return ref

    def wait(self, timeout: float) -> list[tuple[Any, Outcome]]:
        done, self.pending = self.ray.wait(self.pending, num_returns=1, timeout=timeout)
        return [(ref, self.ray.get(ref)) for ref in done]

    def interrupt(self) -> list[tuple[Any, Outcome]]:
        for ref in self.pending:
            self.ray.cancel(ref)  # KeyboardInterrupt in the task: it forwards SIGINT and waits
        finished = []
        for ref in self.pending:
            try:
                finished.append((ref, self.ray.get(ref)))
            except self.ray.exceptions.TaskCancelledError:
                pass  # cancelled before it started: nothing ran
        self.pending = []
        return finished

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


@dataclass
class Tally:
    done: int = 0
    failed: int = 0
    running: int = 0
    queued: int = 0


def _sigterm_as_interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def run_study(
    runs: list[Run],
    root: Path,
    backend: Backend,
    *,
    retries: int = 1,
    progress: bool | None = None,
    on_event: Callable[[str], None] | None = None,
) -> dict[str, Outcome]:
    """Brings every run of ``runs`` to its steps; returns the final failed outcomes by run name.

    Raises :class:`StudyInterrupted` on Ctrl-C/SIGTERM after the running runs checkpointed.
    """
    from tqdm import tqdm

    states = {r.name: inspect(r) for r in runs}  # every conflict is reported before any start
    todo = collections.deque(r for r in runs if states[r.name].status != "done")
    tally = Tally(done=len(runs) - len(todo), queued=len(todo))
    total = sum(r.config.steps for r in runs)
    baseline = {
        r.name: (r.config.steps if states[r.name].status == "done" else states[r.name].step)
        for r in runs
    }
    attempts: collections.Counter[str] = collections.Counter()
    running: dict[Any, Run] = {}
    failed: dict[str, Outcome] = {}
    bar = tqdm(
        total=total,
        initial=sum(baseline.values()),
        unit="step",
        dynamic_ncols=True,
        disable=None if progress is None else not progress,
        desc="study",
    )
    say = on_event or (lambda msg: tqdm.write(msg, file=sys.stderr))
    previous = signal.signal(signal.SIGTERM, _sigterm_as_interrupt)

    def show() -> None:
        now = dict(baseline)
        for run in running.values():
            now[run.name] = max(now[run.name], latest_step(run))
        bar.update(sum(now.values()) - bar.n)
        bar.set_postfix_str(
            f"runs {tally.done}/{len(runs)} done, {tally.running} running, "
            f"{tally.failed} failed, {tally.queued} queued"
        )

    def finished(item: Iterable[tuple[Any, Outcome]]) -> None:
        for handle, outcome in item:
            run = running.pop(handle)
            tally.running -= 1
            if outcome.ok:
                tally.done += 1
                baseline[run.name] = run.config.steps
                say(f"done    {run.name} ({outcome.seconds:.0f} s)")
                continue
            if outcome.interrupted:
                continue
            _record_failure(root, outcome, attempts[run.name])
            if attempts[run.name] <= retries:
                say(f"retry   {run.name}: exit {outcome.returncode}: {outcome.error}")
                todo.append(run)
                tally.queued += 1
            else:
                tally.failed += 1
                failed[run.name] = outcome
                say(
                    f"FAILED  {run.name}: exit {outcome.returncode}: {outcome.error} "
                    f"(log: {_log_path(root, run)})"
                )

    try:
        show()
        while todo or running:
            while todo and len(running) < backend.slots:
                run = todo.popleft()
                attempts[run.name] += 1
                running[backend.submit(run, _log_path(root, run))] = run
                tally.queued -= 1
                tally.running += 1
            finished(backend.wait(1.0))
            show()
    except KeyboardInterrupt:
        say(f"stopping: checkpointing {len(running)} running runs ...")
        finished(backend.interrupt())
        raise StudyInterrupted(
            f"stopped with {tally.done}/{len(runs)} runs done; rerun the same command to continue"
        ) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
        backend.close()
    return failed


def _log_path(root: Path, run: Run) -> Path:
    return root / "logs" / (run.name.replace("/", "__") + ".log")


def _record_failure(root: Path, outcome: Outcome, attempt: int) -> None:
    with (root / "failures.jsonl").open("a") as f:
        f.write(
            json.dumps(
                {
                    **dataclasses.asdict(outcome),
                    "attempt": attempt,
                    "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                }
            )
            + "\n"
        )
