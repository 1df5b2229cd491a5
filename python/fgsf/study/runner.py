"""Executing a study: every run is one ``fgsf train`` process, on local workers or as Ray tasks;
with ``--ensemble K``, runs that can share a batched model go in packs of up to K, each pack one
``fgsf ensemble`` process (:func:`pack`).

The run directory is the source of truth. Before anything starts, each run is inspected: done
(``summary.json`` reached the study's steps), resumable (a checkpoint exists, or a portable
state carried from another machine, from which the replay is rebuilt: ``--resume``), or new.
A directory left with neither is started again: where it logged nothing
(killed in its first minutes) it is cleared, since a fresh start rewrites it identically;
where it logged rows, its checkpoints were lost (the study moved to another machine, whose
bits would differ anyway), and the directory is moved to ``STUDY/lost/RUN/N`` so that its
record survives (:func:`clear`). A directory whose configuration differs from the study's is
an error before any run starts.

Each attempt appends its output to ``STUDY/logs/RUN.log``; a failed attempt is recorded in
``STUDY/failures.jsonl`` and retried (resuming where it can) up to ``retries`` times while
the other runs go on. Every run's process works in the study directory and is given paths
relative to it, so its log and the failures name paths relative to the study directory (a
``resume with: fgsf train --resume runs/...`` is run from there), never the machine's.
Ctrl-C (or SIGTERM) sends SIGINT to every running ``fgsf train``, which checkpoints its
current step and exits; rerunning the study command continues from there.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol

from fgsf.rl import checkpoint, layout, portable
from fgsf.rl.config import TrainConfig, to_flags
from fgsf.rl.process import PARENT_ENV, STOPPED_ON_TIME, Deadline
from fgsf.study.spec import LOST, StudyRun, identity

__all__ = [
    "Job",
    "Outcome",
    "Pack",
    "runs_of",
    "RunState",
    "StudyInterrupted",
    "StudyStopped",
    "clear",
    "execute",
    "inspect",
    "run_study",
    "usable_cpus",
]


class StudyInterrupted(Exception):
    """Ctrl-C or SIGTERM: running runs were checkpointed; rerun the command to continue."""

    status = 130


class StudyStopped(StudyInterrupted):
    """``--stop-at`` came near: running runs were checkpointed, their portable states
    written; rerun the command (on this machine or another) to continue."""

    status = STOPPED_ON_TIME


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


@dataclass(frozen=True)
class Pack:
    """Runs trained together as one ensemble (``fgsf ensemble``): one job of the study."""

    members: tuple[StudyRun, ...]

    @property
    def name(self) -> str:
        return f"{self.members[0].name}+{len(self.members) - 1}"  # e.g. grid/TASK/sac/seed0+3

    @property
    def dir(self) -> Path:
        return self.members[0].dir  # members move in lockstep: its metrics show the pack's

    @property
    def config(self) -> TrainConfig:
        return self.members[0].config

    @property
    def size(self) -> int:
        return len(self.members)


Job = StudyRun | Pack


def runs_of(job: Job) -> tuple[StudyRun, ...]:
    return job.members if isinstance(job, Pack) else (job,)


def pack(runs: list[StudyRun], size: int) -> list[Job]:
    """``runs`` with those that can share an ensemble (same shared settings, at the same
    state on disk) grouped into as few packs of at most ``size`` as they fit in, of
    sizes as even as possible, in study order; the rest, and packs of one, stay single runs."""
    from fgsf.rl.train import SHARED

    groups: dict[tuple[Any, ...], list[StudyRun]] = {}
    jobs: list[Job] = []
    for run in runs:
        state = inspect(run)
        if size < 2 or state.status == "done":
            jobs.append(run)
            continue
        key = (*(getattr(run.config, f) for f in SHARED), state)
        groups.setdefault(key, []).append(run)
    for members in groups.values():
        count = -(-len(members) // size)  # as few packs as fit, as even as they can be
        for i in range(count):
            chunk = tuple(members[i * len(members) // count : (i + 1) * len(members) // count])
            jobs.append(chunk[0] if len(chunk) == 1 else Pack(chunk))
    return jobs


def usable_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def inspect(job: Job) -> RunState:
    """Where ``job`` stands on disk; ``ValueError`` when a directory holds a different run. A
    pack is done when all its members are, else where its unfinished members stand."""
    if isinstance(job, Pack):
        states = [inspect(r) for r in job.members]
        left = [s for s in states if s.status != "done"]
        return left[0] if left else states[0]
    run = job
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
    if portable.exists(run.dir):  # carried from another machine: its replay is rebuilt
        return RunState("resumable", portable.step_of(run.dir))
    return RunState("new", 0)


def latest_step(run: Job) -> int:
    """The last logged step of a running run (from ``metrics.csv``; 0 before the first row)."""
    try:
        with (run.dir / "metrics.csv").open("rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            last = f.read().splitlines()[-1].split(b",", 1)[0]
        return int(last)
    except (OSError, IndexError, ValueError):
        return 0


def clear(run: StudyRun, root: Path) -> Path | None:
    """Make way for a fresh start of ``run``, which has no checkpoint. A directory that logged
    no row is removed (a fresh start rewrites it); one that did is moved to the first free
    ``root/lost/RUN/N`` and that path returned, so a run whose checkpoints stayed on another
    machine keeps its record."""
    if not run.dir.exists():
        return None
    if latest_step(run) == 0:
        shutil.rmtree(run.dir)
        return None
    lost = root / LOST / run.name
    lost.mkdir(parents=True, exist_ok=True)
    n = 1 + max((int(p.name) for p in lost.iterdir() if p.name.isdigit()), default=0)
    shutil.move(run.dir, lost / str(n))
    return lost / str(n)


def _relative(config: TrainConfig, root: Path) -> TrainConfig:
    """``config`` with its ``out`` relative to the study directory, where its process works."""
    return dataclasses.replace(config, out=os.path.relpath(config.out, root))


def _command(job: Job, root: Path, log: Path) -> list[str]:
    """The job's command line, to run in ``root``: its paths are relative to it."""
    if isinstance(job, Pack):
        return _ensemble_command(job, root, log)
    run = job
    state = inspect(run)
    base = [sys.executable, "-m", "fgsf.cli", "train"]
    if state.status == "resumable":
        where = os.path.relpath(run.dir, root)
        return [*base, "--resume", where, "--steps", str(run.config.steps)]
    clear(run, root)
    return [*base, *to_flags(_relative(run.config, root))]


def _ensemble_command(job: Pack, root: Path, log: Path) -> list[str]:
    """``fgsf ensemble`` for the pack's unfinished members, listed in a file beside its log;
    it resumes them when they all hold checkpoints (a pack's members are at one state)."""
    states = {r.name: inspect(r).status for r in job.members}
    members = [r for r in job.members if states[r.name] != "done"]
    for run in members:
        if states[run.name] == "new":
            clear(run, root)
    listing = log.with_suffix(".members.json")
    # Whole configs, ``out`` too: a run's config.json leaves it out, a listing says where to train.
    configs = [_relative(r.config, root).to_dict() for r in members]
    listing.write_text(json.dumps(configs, indent=1))
    where = os.path.relpath(listing, root)
    return [sys.executable, "-m", "fgsf.cli", "ensemble", "--members", where]


def _error_of(log: Path, start: int) -> str:
    """The attempt's ``fgsf train: error`` line, else its last non-empty line."""
    with log.open("rb") as f:
        f.seek(start)
        lines = [ln.strip() for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith(("fgsf train: error", "fgsf ensemble: error"))]
    return (errors or lines or ["(no output)"])[-1][:500]


def execute(run: Job, root: Path, threads: int, stop: threading.Event | None = None) -> Outcome:
    """Runs (or resumes) ``run`` of the study in ``root`` to its steps in a child process working
    in ``root``; blocks until it exits.

    The child gets its own session so that a terminal's Ctrl-C reaches it only through us,
    once: on ``stop`` (local workers) or ``KeyboardInterrupt`` (``ray.cancel``) it is sent
    SIGINT and waited for while it checkpoints. Should this process die outright, the child
    gets SIGTERM from the kernel (``FGSF_PARENT_PID``, see ``fgsf.cli``) and checkpoints too.
    """
    t0 = time.monotonic()
    try:
        return _execute(run, root, threads, stop, t0)
    except Exception as e:
        return Outcome(run.name, -1, False, f"{type(e).__name__}: {e}", time.monotonic() - t0)


def _execute(
    run: Job, root: Path, threads: int, stop: threading.Event | None, t0: float
) -> Outcome:
    log = _log_path(root, run)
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
        argv = _command(run, root, log)
        out.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n".encode())
        out.flush()
        proc = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=root, start_new_session=True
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

    def submit(self, run: Job, root: Path) -> Any: ...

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

    def submit(self, run: Job, root: Path) -> cf.Future[Outcome]:
        future = self.pool.submit(execute, run, root, self.threads, self.stop)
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

    def submit(self, run: Job, root: Path) -> Any:
        ref = self.task.remote(run, root, self.threads)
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


class _Schedule:
    """The jobs of a study as it runs: queued, running, done and failed, counted in runs (a
    pack of K members counts K), with the step bar that shows them."""

    def __init__(
        self,
        runs: list[Job],
        root: Path,
        backend: Backend,
        retries: int,
        progress: bool | None,
        say: Callable[[str], None],
    ) -> None:
        from tqdm import tqdm

        states = {r.name: inspect(r) for r in runs}  # every conflict is reported before any start
        self.root, self.backend, self.retries, self.say = root, backend, retries, say
        self.todo = collections.deque(r for r in runs if states[r.name].status != "done")
        self.size = {r.name: len(runs_of(r)) for r in runs}
        self.count = sum(self.size.values())
        queued = sum(self.size[r.name] for r in self.todo)
        self.tally = Tally(done=self.count - queued, queued=queued)
        self.baseline = {
            r.name: self.size[r.name]
            * (r.config.steps if states[r.name].status == "done" else states[r.name].step)
            for r in runs
        }
        self.attempts: collections.Counter[str] = collections.Counter()
        self.running: dict[Any, Job] = {}
        self.failed: dict[str, Outcome] = {}
        self.bar = tqdm(
            total=sum(r.config.steps * self.size[r.name] for r in runs),
            initial=sum(self.baseline.values()),
            unit="step",
            dynamic_ncols=True,
            disable=None if progress is None else not progress,
            desc="study",
        )

    def clear_lost(self) -> None:
        """Moves the record of each new run that logged steps but holds no checkpoint (another
        machine's) to ``lost/``, saying so: it starts again from step 0."""
        for member in (r for job in self.todo for r in runs_of(job) if inspect(r).status == "new"):
            logged = latest_step(member)
            moved = clear(member, self.root)
            if moved is not None:
                self.say(
                    f"lost    {member.name}: logged {logged:,} steps but holds no checkpoint "
                    f"(another machine's?); its record moved to "
                    f"{os.path.relpath(moved, self.root)}, starting again from step 0"
                )

    def done(self) -> str:
        return f"{self.tally.done}/{self.count} runs done"

    def show(self) -> None:
        now = dict(self.baseline)
        for run in self.running.values():
            now[run.name] = max(now[run.name], self.size[run.name] * latest_step(run))
        self.bar.update(sum(now.values()) - self.bar.n)
        t = self.tally
        self.bar.set_postfix_str(
            f"runs {t.done}/{self.count} done, {t.running} running, "
            f"{t.failed} failed, {t.queued} queued"
        )

    def submit(self) -> None:
        """Queued jobs into the backend's free slots."""
        while self.todo and len(self.running) < self.backend.slots:
            run = self.todo.popleft()
            self.attempts[run.name] += 1
            self.running[self.backend.submit(run, self.root)] = run
            self.tally.queued -= self.size[run.name]
            self.tally.running += self.size[run.name]

    def finished(self, item: Iterable[tuple[Any, Outcome]]) -> None:
        """Books the jobs that ended: done, interrupted (as they were), queued again while
        they have retries left, or failed."""
        for handle, outcome in item:
            run = self.running.pop(handle)
            n = self.size[run.name]
            self.tally.running -= n
            if outcome.ok:
                self.tally.done += n
                self.baseline[run.name] = n * run.config.steps
                self.say(f"done    {run.name} ({outcome.seconds:.0f} s)")
                continue
            if outcome.interrupted:
                continue
            _record_failure(self.root, outcome, self.attempts[run.name])
            if self.attempts[run.name] <= self.retries:
                self.say(f"retry   {run.name}: exit {outcome.returncode}: {outcome.error}")
                self.todo.append(run)
                self.tally.queued += n
            else:
                self.tally.failed += n
                self.failed[run.name] = outcome
                self.say(
                    f"FAILED  {run.name}: exit {outcome.returncode}: {outcome.error} "
                    f"(log: {_log_path(self.root, run)})"
                )


def run_study(
    runs: list[Job],
    root: Path,
    backend: Backend,
    *,
    retries: int = 1,
    progress: bool | None = None,
    on_event: Callable[[str], None] | None = None,
    stop_at: float | None = None,
) -> dict[str, Outcome]:
    """Brings every job of ``runs`` (runs, or packs of them) to its steps; returns the final
    failed outcomes by job name. Counts and progress are in runs and their steps.

    Raises :class:`StudyInterrupted` on Ctrl-C/SIGTERM after the running runs checkpointed;
    :class:`StudyStopped` the same way in time to be done by ``stop_at`` (seconds since the
    epoch): a run's stop writes its full checkpoint and portable state, which takes tens of
    seconds at 10^6 transitions, so stopping starts 90 s before it.
    """
    from tqdm import tqdm

    say = on_event or (lambda msg: tqdm.write(msg, file=sys.stderr))
    jobs = _Schedule(runs, root, backend, retries, progress, say)
    jobs.clear_lost()
    previous = signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    deadline = Deadline(stop_at, margin=90.0)
    try:
        jobs.show()
        while jobs.todo or jobs.running:
            if deadline.due():
                running = len(jobs.running)
                say(f"stopping: {running} running runs checkpoint to be done by {deadline}")
                jobs.finished(backend.interrupt())
                raise StudyStopped(
                    f"stopped on time with {jobs.done()}; rerun the same command to continue"
                )
            jobs.submit()
            jobs.finished(backend.wait(1.0))
            jobs.show()
    except KeyboardInterrupt:
        say(f"stopping: checkpointing {len(jobs.running)} running runs ...")
        jobs.finished(backend.interrupt())
        raise StudyInterrupted(
            f"stopped with {jobs.done()}; rerun the same command to continue"
        ) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        jobs.bar.close()
        backend.close()
    return jobs.failed


def _log_path(root: Path, run: Job) -> Path:
    return root / "logs" / (run.name.replace("/", "__") + ".log")


def _within(text: str, root: Path) -> str:
    """``text`` with the paths under ``root`` relative to it: an error raised here, not in the
    run's process, names them as this process was given them."""
    for prefix in sorted({str(root.resolve()), str(root)}, key=len, reverse=True):
        if prefix != ".":
            text = re.sub(rf"(?<![\w./-]){re.escape(prefix + os.sep)}", "", text)
    return text


def _record_failure(root: Path, outcome: Outcome, attempt: int) -> None:
    """Appends the failed attempt to ``failures.jsonl``, its paths relative to ``root``."""
    with (root / "failures.jsonl").open("a") as f:
        f.write(
            json.dumps(
                {
                    **dataclasses.asdict(outcome),
                    "error": _within(outcome.error, root),
                    "attempt": attempt,
                    "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                }
            )
            + "\n"
        )
