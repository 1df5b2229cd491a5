"""A run's portable resume state: what outlives the machine that trained the run.

A full checkpoint is mostly its replay buffer (652 MiB of a quadruped's 10^6 transitions),
which the run can make again: the buffer is a function of the actions it took and of where
each episode started. So beside its checkpoints a run keeps ``RUN/portable/``:

- ``chunk_NNNNNNNNN.xz`` (the number its first step): the actions of up to ``chunk_steps``
  consecutive steps and the record of every episode that ended among them (its first step and
  length, the task's random state at its reset, the physics state that reset produced, running
  digests of every step's physics, observation and reward, and its physics every
  :data:`~fgsf.rl.envs.MARK_EVERY` steps). Each checkpoint writes every step since the last
  chunk, and a chunk never changes once written, so committing a growing run adds each step
  once. The arrays' bytes are stored plane by plane (every value's first byte, then every
  second, ...), an uncompressed npz compressed by xz: a trained policy's float32 actions have
  two bytes of noise in their mantissa, which no compressor removes, and two that this way
  compress (1.94 MB for a quadruped's 50,000 steps, 2.18 by zlib as they come).
- ``state.pt.xz``: the checkpoint without its replay (agent, Adam, streams, loop and method
  state, the episode in progress), xz-compressed.
- ``index.json``: the step, and the SHA-256 of every file above, written last.

:func:`load` verifies all of it before anything in the run directory changes, then rebuilds
the replay by re-simulating each episode the buffer holds from its stored start (a progress
bar on a terminal). The physics must come out exactly as recorded, episode by episode, or the
rebuild is refused naming the episode, the first step where it parted and by how much; where
the physics agrees and only observations or rewards differ (the observation function's
numerics on another CPU, such as numpy's AVX-512 ``arcsinh``), the rebuild goes on with the
bits of this machine and :attr:`Rebuilt.differed` says how many episodes differed, which the
run records in its provenance. Everything loads without running code (npz without pickle,
``torch.load(weights_only=True)``). States of format ``fgsf-portable-1`` (``chunk_NNNNNN.npz``
of exactly ``chunk_steps`` steps compressed by zlib, ``state.pt`` holding the actions since the
last of them) are read as well, and a run resumed from one goes on in this format.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import lzma
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fgsf.rl import checkpoint
from fgsf.rl.envs import MARK_EVERY, Episode, Step, make_env
from fgsf.rl.replay import ReplayBuffer

__all__ = [
    "CHUNK_STEPS",
    "DIR",
    "FORMAT",
    "Experience",
    "PortableError",
    "Rebuilt",
    "STATE",
    "exists",
    "load",
    "remove",
    "step_of",
    "write",
]

FORMAT = "fgsf-portable-2"
_READ = ("fgsf-portable-1", FORMAT)  # the formats this fgsf resumes from
DIR = "portable"
STATE, _INDEX = "state.pt.xz", "index.json"
# 1.9 MB of a quadruped's actions (12 float32 a step): twenty files at 10^6 steps, more where
# checkpoints or stops fall between.
CHUNK_STEPS = 50_000

# An episode record's columns and their dtypes, as a chunk stores them one row an episode.
_COLUMNS = {
    "start": np.int64,
    "length": np.int64,
    "rng_keys": np.uint32,  # the task's MT19937 state at the reset: 624 words
    "rng_pos": np.int64,
    "rng_has_gauss": np.int64,
    "rng_cached": np.float64,
    "physics": np.float64,  # the state the reset produced
    "digests": np.uint8,  # [3, 32]: physics, obs and reward, as Episode.DIGESTS
    "marks": np.float64,  # [length // MARK_EVERY, physics dims]
}


_DTYPES = {"actions": np.float32, **_COLUMNS}  # every array a chunk holds

Record = dict[str, Any]  # one episode's row (or a chunk's columns), by _COLUMNS' names


class PortableError(checkpoint.CheckpointError):
    """A portable state is missing a part, damaged, of another format or of another run, or
    its rebuild did not give back the physics it recorded."""


def _record(episode: Episode, start: int) -> Record:
    """The finished ``episode``'s row, that began at step ``start``."""
    _, keys, pos, has_gauss, cached = episode.start_state
    return {
        "start": np.int64(start),
        "length": np.int64(len(episode.actions)),
        "rng_keys": np.asarray(keys, dtype=np.uint32),
        "rng_pos": np.int64(pos),
        "rng_has_gauss": np.int64(has_gauss),
        "rng_cached": np.float64(cached),
        "physics": episode.start_physics.copy(),
        "digests": np.frombuffer(b"".join(episode.digests.values()), np.uint8).reshape(3, 32),
        "marks": np.array(episode.marks, dtype=np.float64).reshape(
            len(episode.marks), episode.start_physics.size
        ),
    }


def _stack(records: list[Record], physics_dims: int) -> Record:
    """Rows to columns; the marks of every episode one after the other."""
    out: Record = {}
    for name, dtype in _COLUMNS.items():
        rows = [r[name] for r in records]
        if name == "marks":
            out[name] = np.concatenate(rows) if rows else np.empty((0, physics_dims))
        else:
            out[name] = np.array(rows, dtype=dtype).reshape(len(rows), *_shape(name, physics_dims))
    return out


def _shape(name: str, physics_dims: int) -> tuple[int, ...]:
    return {"rng_keys": (624,), "physics": (physics_dims,), "digests": (3, 32)}.get(name, ())


def _unstack(columns: Record) -> list[Record]:
    rows, at = [], 0
    for i in range(len(columns["start"])):
        row = {k: columns[k][i] for k in _COLUMNS if k != "marks"}
        count = int(row["length"]) // MARK_EVERY
        row["marks"] = columns["marks"][at : at + count]
        at += count
        rows.append(row)
    return rows


def _pack(arrays: dict[str, np.ndarray]) -> bytes:
    """A chunk's bytes: each array as its byte planes (first bytes of every value, then the
    second, ...) in an uncompressed npz, all of it compressed by xz."""
    planes: dict[str, Any] = {}
    for name, a in arrays.items():
        a = np.ascontiguousarray(a, dtype=_DTYPES[name])
        width = a.dtype.itemsize
        planes[name] = (
            a.reshape(-1).view(np.uint8).reshape(a.size, width).T.reshape(width, *a.shape)
        )
    buf = io.BytesIO()
    np.savez(buf, **planes)
    return lzma.compress(buf.getvalue())


def _unpack(name: str, blob: bytes) -> dict[str, np.ndarray]:
    """The arrays of chunk file ``name``: of this format (``.xz``) or of format 1 (an npz)."""
    if not name.endswith(".xz"):
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    with np.load(io.BytesIO(lzma.decompress(blob)), allow_pickle=False) as z:
        planes = {k: z[k] for k in z.files}
    return {
        k: p.reshape(p.shape[0], -1).T.copy().view(_DTYPES[k]).reshape(p.shape[1:])
        for k, p in planes.items()
    }


@dataclass
class Experience:
    """Everything a run did in its environment, as the portable state keeps it: the chunks
    written so far (name, SHA-256, first step, steps), and since them the actions and the
    records of the episodes that ended."""

    act_dim: int
    physics_dims: int
    chunk_steps: int = field(default_factory=lambda: CHUNK_STEPS)  # read when made: tests set it
    chunks: list[dict[str, Any]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    episodes: list[Record] = field(default_factory=list)

    @property
    def first(self) -> int:
        """The first step not in a chunk."""
        return int(self.chunks[-1]["first"]) + int(self.chunks[-1]["steps"]) if self.chunks else 0

    def step(self, episode: Episode, action: np.ndarray, step: int) -> Step:
        """Takes ``action`` in ``episode`` as the run's step ``step`` (counted from 1) and books
        it; an episode that ends is booked and a new one started. Returns the step's result
        (its ``obs`` the episode's last where it ended)."""
        result = episode.step(action)
        self.actions.append(action)
        if result.terminated or result.truncated:
            self.episodes.append(_record(episode, step - len(episode.actions)))
            episode.start()
        return result

    def flush(self, folder: Path) -> None:
        """Writes every step not yet in a chunk to ``folder`` and drops it from memory: a chunk
        ends at a multiple of ``chunk_steps`` or at the last step taken, and the next one goes
        on from there, so a stop between them stores no step twice."""
        while self.actions:
            first = self.first
            end = min(first + len(self.actions), (first // self.chunk_steps + 1) * self.chunk_steps)
            done = [r for r in self.episodes if int(r["start"] + r["length"]) <= end]
            data = {
                "actions": np.array(self.actions[: end - first], dtype=np.float32),
                **_stack(done, self.physics_dims),
            }
            name = f"chunk_{first:09d}.xz"
            blob = _pack(data)
            folder.mkdir(parents=True, exist_ok=True)
            checkpoint.write_atomically(folder / name, lambda f: f.write(blob))
            sha = hashlib.sha256(blob).hexdigest()
            self.chunks.append({"file": name, "sha256": sha, "first": first, "steps": end - first})
            del self.actions[: end - first]
            self.episodes = self.episodes[len(done) :]

    def chunks_in(self, folder: Path) -> bool:
        """Whether every chunk written so far is still in ``folder`` (a finished run's are
        removed with its portable state)."""
        return all((folder / str(c["file"])).exists() for c in self.chunks)

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of it (tensors and plain values: ``weights_only`` loads)."""
        columns = _stack(self.episodes, self.physics_dims)
        return {
            "chunk_steps": self.chunk_steps,
            "chunks": [dict(c) for c in self.chunks],
            "actions": torch.from_numpy(
                np.array(self.actions, dtype=np.float32).reshape(-1, self.act_dim)
            ),
            "episodes": {
                k: torch.from_numpy(v.astype(np.int64) if v.dtype == np.uint32 else v)
                for k, v in columns.items()
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.chunk_steps = int(state["chunk_steps"])
        self.chunks = [dict(c) for c in state["chunks"]]
        self.actions = list(state["actions"].numpy())
        columns = {k: v.numpy().astype(_COLUMNS[k]) for k, v in state["episodes"].items()}
        self.episodes = _unstack(columns)


def _folder(run_dir: Path) -> Path:
    return run_dir / DIR


def exists(run_dir: Path) -> bool:
    return (_folder(run_dir) / _INDEX).exists()


def _index(run_dir: Path) -> dict[str, Any]:
    path = _folder(run_dir) / _INDEX
    try:
        index = json.loads(path.read_text())
        assert isinstance(index, dict) and {"format", "step", "state", "chunks"} <= set(index)
    except (OSError, ValueError, AssertionError) as e:
        raise PortableError(f"{path} is not a portable state's index ({e})") from None
    if index["format"] not in _READ:
        raise PortableError(
            f"{path} is a portable state of format {index['format']!r}; this fgsf reads "
            f"{' and '.join(map(repr, _READ))}: resume it with the version that wrote it"
        )
    return index


def step_of(run_dir: Path) -> int:
    """The step of the run's portable state; :class:`PortableError` when it is unreadable."""
    return int(_index(run_dir)["step"])


def write(run_dir: Path, payload: dict[str, Any]) -> None:
    """Writes the run's portable state of ``payload`` (a checkpoint's, its experience flushed
    to chunks first: :meth:`Experience.flush`): the state file, then ``index.json``, each
    atomically, so a stop at any moment leaves the previous state or the new one whole; then
    removes what the index no longer names (the files of an older format or a later step)."""
    folder = _folder(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v for k, v in payload.items() if k != "replay"}
    buf = io.BytesIO()
    torch.save(state, buf)
    blob = lzma.compress(buf.getvalue())
    checkpoint.write_atomically(folder / STATE, lambda f: f.write(blob))
    index = {
        "format": FORMAT,
        "step": int(payload["step"]),
        "state": {"file": STATE, "sha256": hashlib.sha256(blob).hexdigest()},
        "chunks": payload["experience"]["chunks"],
    }
    text = json.dumps(index, indent=1).encode()
    checkpoint.write_atomically(folder / _INDEX, lambda f: f.write(text))
    named = {_INDEX, STATE, *(str(c["file"]) for c in index["chunks"])}
    for path in folder.iterdir():
        if path.name not in named:
            path.unlink()


def remove(run_dir: Path) -> None:
    """Removes the run's portable state (a finished run no longer needs it)."""
    folder = _folder(run_dir)
    if folder.exists():
        for path in folder.iterdir():
            path.unlink()
        folder.rmdir()


def _read(folder: Path, entry: dict[str, Any], what: str) -> bytes:
    path = folder / str(entry["file"])
    try:
        blob = path.read_bytes()
    except OSError:
        raise PortableError(f"{path}: {what} is missing") from None
    if hashlib.sha256(blob).hexdigest() != entry["sha256"]:
        raise PortableError(f"{path}: {what} is damaged or truncated (SHA-256 mismatch)")
    return blob


def _chunk(folder: Path, entry: dict[str, Any], act_dim: int) -> Record:
    blob = _read(folder, entry, f"the chunk of steps {entry['first']:,}+")
    try:
        data = _unpack(str(entry["file"]), blob)
    except Exception as e:
        raise PortableError(f"{folder / entry['file']} cannot be read: {e}") from None
    if data.get("actions", np.empty(0)).shape != (entry["steps"], act_dim):
        raise PortableError(f"{folder / entry['file']}: its actions are not {entry['steps']} steps")
    return data


@dataclass
class Rebuilt:
    """What a rebuild did: the episodes re-simulated, those whose reset came out other here
    (and were started from their stored physics), and those whose observations or rewards
    differed while the physics agreed."""

    episodes: int = 0
    starts_set: int = 0
    differed: dict[str, int] = field(default_factory=lambda: {"obs": 0, "reward": 0})

    def as_provenance(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _parted(record: Record, episode: Episode, start: int, done: int) -> PortableError:
    """The error of an episode whose physics did not come out as recorded."""
    for k, (want, got) in enumerate(zip(record["marks"], episode.marks)):
        if not np.array_equal(want, got):
            gap = float(np.max(np.abs(want - got)))
            return PortableError(
                f"the physics of the episode that starts at step {start:,} parts from its "
                f"record by step {start + (k + 1) * MARK_EVERY:,} (after step "
                f"{start + k * MARK_EVERY:,}), by up to {gap:.3g}: this machine's MuJoCo "
                "does not simulate it as the machine that wrote it did; resume it there"
            )
    return PortableError(
        f"the physics of the episode that starts at step {start:,} parts from its record "
        f"within its last {done % MARK_EVERY or MARK_EVERY} steps (of {done}): this machine's "
        "MuJoCo does not simulate it as the machine that wrote it did; resume it there"
    )


def _episodes(
    folder: Path, index: dict[str, Any], experience: dict[str, Any], act_dim: int, end: int
) -> tuple[int, list[Record], np.ndarray]:
    """The first step held (0, or the oldest chunk kept's), every finished episode's record
    and every action since, the episodes checked to follow on from each other without a gap
    up to ``end``, where the episode in progress began."""
    records, actions = [], []
    for entry in index["chunks"]:
        data = _chunk(folder, entry, act_dim)
        actions.append(data["actions"])
        records += _unstack({k: data[k] for k in _COLUMNS})
    tail = experience["actions"].numpy()
    actions.append(tail)
    records += _unstack(
        {k: v.numpy().astype(_COLUMNS[k]) for k, v in experience["episodes"].items()}
    )
    first = at = int(index["chunks"][0]["first"]) if index["chunks"] else 0
    for start, length in [*((int(r["start"]), int(r["length"])) for r in records), (end, 0)]:
        if start != at:
            raise PortableError(
                f"{folder}: the record of the episode that starts at step {at:,} is missing "
                f"(the next one starts at {start:,})"
            )
        at += length
    return first, records, np.concatenate(actions)


def load(
    run_dir: Path, capacity: int, task: str, seed: int, progress: bool | None = None
) -> tuple[dict[str, Any], Rebuilt]:
    """The checkpoint payload of the run's portable state, its replay (of ``capacity``)
    rebuilt, and what the rebuild found; :class:`PortableError` naming what is wrong."""
    from tqdm import tqdm

    folder = _folder(run_dir)
    index = _index(run_dir)
    name = str(index["state"]["file"])
    blob = _read(folder, index["state"], "the state file")
    try:
        raw = lzma.decompress(blob) if name.endswith(".xz") else blob
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as e:
        raise PortableError(f"{folder / name} cannot be read: {e}") from None
    if state.get("format") != checkpoint.FORMAT:
        raise PortableError(
            f"{folder / name} holds a checkpoint of format {state.get('format')!r}; this "
            f"fgsf reads {checkpoint.FORMAT!r}"
        )
    config = state["config"]
    if (config["task"], config["seed"]) != (task, seed):
        raise PortableError(
            f"{folder} is the portable state of {config['task']} seed {config['seed']}, "
            f"not of this run ({task} seed {seed})"
        )
    step = int(state["step"])
    if step != int(index["step"]):
        raise PortableError(f"{folder}: its index is of step {index['step']}, its state of {step}")
    env = make_env(task, seed, config.get("task_kwargs", ""))
    in_progress = state["episode_actions"].numpy()
    first, records, actions = _episodes(
        folder, index, state["experience"], env.act_dim, step - len(in_progress)
    )
    if len(actions) != step - first:  # the episodes, checked there, cover them exactly
        raise PortableError(
            f"{folder}: its actions cover {len(actions):,} steps from {first:,}, not the "
            f"{step - first:,} to the {step:,} of its state"
        )
    buffer = ReplayBuffer(capacity, env.obs_dim, env.act_dim)
    window = step - min(step, capacity)  # the first step the buffer holds
    rebuilt = Rebuilt()
    episode = Episode(env)
    bar = tqdm(
        total=step - window,
        unit="step",
        desc="rebuilding the replay",
        disable=None if progress is None else not progress,
        dynamic_ncols=True,
    )

    def replay(record: dict[str, Any], steps: np.ndarray, start: int) -> None:
        def add(obs: np.ndarray, action: np.ndarray, result: Any) -> None:
            if start + len(episode.actions) > window:
                buffer.add(obs, action, result.reward, result.obs, result.terminated)
                bar.update(1)

        rng = ("MT19937", record["rng_keys"], record["rng_pos"], record["rng_has_gauss"])
        rebuilt.starts_set += episode.replay(
            (*rng, record["rng_cached"]), record["physics"], steps, add
        )
        rebuilt.episodes += 1
        want = dict(zip(Episode.DIGESTS, (bytes(d) for d in record["digests"])))
        if episode.digests["physics"] != want["physics"]:
            raise _parted(record, episode, start, len(steps))
        for name in ("obs", "reward"):
            rebuilt.differed[name] += episode.digests[name] != want[name]

    at = first
    with bar:
        for r in records:
            length = int(r["length"])
            if at + length > window:
                replay(r, actions[at - first : at - first + length], at)
            at += length
        d = state["episode_start_state"]
        current = {
            "rng_keys": d["keys"].numpy().astype(np.uint32),
            "rng_pos": d["pos"],
            "rng_has_gauss": d["has_gauss"],
            "rng_cached": d["cached"],
            "physics": state["episode_start_physics"].numpy(),
            "digests": [v.numpy() for v in state["episode_digests"].values()],
            "marks": state["episode_marks"].numpy(),
        }
        replay(current, in_progress, at)
    state["replay"] = buffer.state_dict()
    return state, rebuilt


def from_checkpoint(run_dir: Path, progress: bool | None = None) -> int:
    """Writes ``run_dir``'s portable state from its newest full checkpoint, of this format or
    the one before it (``fgsf-train-5``, which kept no experience log), by re-simulating the run
    from step 0 with the actions its replay holds: each transition must come out as the replay
    holds it, bit for bit, so this works on the machine that trained the run, with a replay
    that still holds every step. Returns the step; :class:`PortableError` otherwise."""
    from tqdm import tqdm

    payload = checkpoint.load(run_dir, accept=(checkpoint.FORMAT, "fgsf-train-5"))
    config, step = payload["config"], int(payload["step"])
    replay = payload["replay"]
    in_progress = payload["episode_actions"].numpy()
    if int(replay["size"]) != step:
        raise PortableError(
            f"{run_dir}: its replay holds {int(replay['size']):,} of its {step:,} steps; a "
            "portable state can be made from a checkpoint only while the replay holds them all"
        )
    env = make_env(config["task"], int(config["seed"]), config.get("task_kwargs", ""))
    if not env.settable:
        raise PortableError(
            f"{run_dir}: task {config['task']!r} cannot be set to a stored state (no MuJoCo), "
            "so it has no portable state; resume it from its full checkpoints"
        )
    experience = Experience(env.act_dim, len(env.physics_state()))
    episode = Episode(env)  # the run's first reset, from the task's seeded random state
    obs, actions = replay["obs"].numpy(), replay["action"].numpy()
    next_obs, rewards = replay["next_obs"].numpy(), replay["reward"].numpy()
    bar = tqdm(
        range(step), desc="re-simulating", disable=None if progress is None else not progress
    )
    for t in bar:
        before = episode.obs
        result = experience.step(episode, actions[t], t + 1)
        if not (
            np.array_equal(before, obs[t])
            and np.array_equal(result.obs, next_obs[t])
            and np.float32(result.reward) == rewards[t]
        ):
            raise PortableError(
                f"{run_dir}: re-simulating step {t:,} did not give back the transition its "
                "replay holds; make the portable state on the machine that trained the run"
            )
    if not np.array_equal(np.array(episode.actions).reshape(in_progress.shape), in_progress):
        raise PortableError(f"{run_dir}: the episode in progress is not the replay's last one")
    experience.flush(run_dir / DIR)
    payload = {
        **payload,
        **episode.state_dict(),
        "format": checkpoint.FORMAT,
        "experience": experience.state_dict(),
    }
    write(run_dir, payload)
    return step
