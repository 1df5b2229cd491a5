"""The training process's ties to the world: a lock on the directory it writes, its death
with the study that started it, and the time it must stop by (``--stop-at``).

A directory is locked with an OS file lock (``flock`` on ``DIR/.lock``), which the kernel drops
when the process exits however it exits, so a SIGKILLed run leaves no stale lock; the file
keeps the holder's pid for the message that refuses a second writer.
"""

from __future__ import annotations

import datetime as dt
import fcntl
import os
import re
import signal
import sys
import time
from pathlib import Path

__all__ = [
    "PARENT_ENV",
    "STOPPED_ON_TIME",
    "DirectoryLock",
    "DirectoryLocked",
    "Deadline",
    "die_with_parent",
    "parse_stop_at",
]

# The exit status of a training or study stopped by --stop-at: EX_TEMPFAIL, "try again later",
# which batch schedulers read as "requeue"; the run is checkpointed and resumes from there.
STOPPED_ON_TIME = 75

PARENT_ENV = "FGSF_PARENT_PID"
LOCK_FILE = ".lock"


class DirectoryLocked(RuntimeError):
    """Another process holds the directory's lock."""


class DirectoryLock:
    """An exclusive lock on ``directory`` (created if missing) until :meth:`release` or exit.

    ``what`` names the directory in the refusal ("run directory", "study directory").
    """

    def __init__(self, directory: Path, what: str) -> None:
        self._fd: int | None = None
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / LOCK_FILE
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DirectoryLocked(
                f"{directory}: the {what} is in use by process {holder}; wait "
                "for it to finish or stop it, then run this again"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def die_with_parent() -> None:
    """Under ``fgsf study``, SIGTERM on the study's death: it checkpoints and exits, no orphan.

    The study sets ``FGSF_PARENT_PID``; Linux's PR_SET_PDEATHSIG delivers the signal when
    that parent goes, even by SIGKILL. Elsewhere (or outside a study) this does nothing.
    """
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != int(parent):  # it died before prctl took effect
        raise SystemExit(f"fgsf train: the study process {parent} is gone; not starting")


_UNITS = {"s": 1, "m": 60, "h": 3600}


def parse_stop_at(text: str, now: float | None = None) -> float:
    """The moment ``--stop-at`` names, in seconds since the epoch: ``+90s``, ``+25m``, ``+2h``
    (from now), ``HH:MM`` (its next occurrence, local time) or an ISO date and time
    (``2026-12-24T16:30``; local time unless it names its zone). ``ValueError`` otherwise,
    or for a moment already past."""
    now = time.time() if now is None else now
    relative = re.fullmatch(r"\+(\d+(?:\.\d+)?)([smh])", text.strip())
    clock = re.fullmatch(r"(\d{1,2}):(\d{2})", text.strip())
    if relative:
        return now + float(relative[1]) * _UNITS[relative[2]]
    if clock:
        hour, minute = int(clock[1]), int(clock[2])
        if hour > 23 or minute > 59:
            raise ValueError(f"--stop-at {text}: not a time of day")
        today = dt.datetime.fromtimestamp(now).replace(hour=hour, minute=minute, second=0)
        moment = today.timestamp()
        return moment if moment > now else moment + 86_400
    try:
        moment = dt.datetime.fromisoformat(text.strip()).timestamp()
    except ValueError:
        raise ValueError(
            f"--stop-at {text}: give +90s, +25m, +2h, HH:MM or an ISO date and time"
        ) from None
    if moment <= now:
        raise ValueError(f"--stop-at {text}: that moment has passed")
    return moment


class Deadline:
    """When to start stopping so as to be done by ``at`` (seconds since the epoch, or None for
    never): ``margin`` seconds before it, plus twice the longest stop measured so far
    (:meth:`measured`), since a stop writes checkpoints whose time grows with the replay."""

    def __init__(self, at: float | None, margin: float) -> None:
        self.at, self.margin, self.longest = at, margin, 0.0

    def due(self) -> bool:
        return self.at is not None and time.time() + self.margin + 2 * self.longest >= self.at

    def measured(self, seconds: float) -> None:
        self.longest = max(self.longest, seconds)

    def __str__(self) -> str:
        return (
            "never"
            if self.at is None
            else dt.datetime.fromtimestamp(self.at).isoformat(" ", "seconds")
        )
