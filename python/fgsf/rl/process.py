"""The training process's ties to the world: a lock on the directory it writes, and its death
with the study that started it.

A directory is locked with an OS file lock (``flock`` on ``DIR/.lock``), which the kernel drops
when the process exits however it exits, so a SIGKILLed run leaves no stale lock; the file
keeps the holder's pid for the message that refuses a second writer.
"""

from __future__ import annotations

import fcntl
import os
import signal
import sys
from pathlib import Path

__all__ = ["PARENT_ENV", "DirectoryLock", "DirectoryLocked", "die_with_parent"]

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
