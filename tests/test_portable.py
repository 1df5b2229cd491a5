"""The portable resume state: a run resumed from it alone, its checkpoints gone, is the run that
never stopped; every damaged or foreign state is refused by name with the run directory left
byte for byte as it was; ``--stop-at`` stops a study on time and it goes on from there."""

from __future__ import annotations

import hashlib
import io
import json
import lzma
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY, run_cli
from fgsf.rl import checkpoint, portable
from fgsf.rl.config import TrainConfig
from fgsf.rl.envs import DMCEnv, Episode
from fgsf.rl.process import STOPPED_ON_TIME, Deadline, parse_stop_at
from fgsf.rl.train import Trainer
from test_train_cli import assert_same_metrics

# Cartpole's episodes are 1,000 steps; chunks of 500 make runs of 2,600 steps hold full chunks
# (the second holding the first episode's record), one cut short by a stop and an episode in
# progress.
CHUNK = 500
STEPS = 2_600


@pytest.fixture(autouse=True)
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(portable, "CHUNK_STEPS", CHUNK)


def config(out: Path, **overrides: object) -> TrainConfig:
    base = {"steps": STEPS, "checkpoint_every": 1_300, "log_every": 100, "eval_every": 1_300}
    return TrainConfig(**{**TINY, **base, "out": str(out), **overrides})


def train_to(
    cfgs: list[TrainConfig], step: int, resume: bool = False
) -> list[dict[str, torch.Tensor]]:
    """Trains (or resumes) ``cfgs`` together to ``step``, checkpoints, stops as a machine's end
    would; returns each run's replay as it stood."""
    trainer = Trainer(cfgs, resume=resume)
    while trainer.live[0].state.step < step:
        trainer.step()
    trainer._checkpoint()
    replays = [r.buffer.state_dict() for r in trainer.runs]
    trainer.close()
    return replays  # type: ignore[return-value]


def carry(run_dir: Path) -> None:
    """What reaches the next machine: everything but the full checkpoints."""
    shutil.rmtree(run_dir / "checkpoints")


def same(a: object, b: object) -> bool:
    """Equal bit for bit, tensors and nested containers of them alike."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    return a == b


@pytest.mark.slow
@pytest.mark.parametrize(
    ("method", "stop", "firsts"),
    [("sac", 1_300, [0, 500, 1_000]), ("fgsf", 2_000, [0, 500, 1_000, 1_300, 1_500])],
    ids=["sac-mid-episode", "fgsf-at-end"],
)
def test_a_run_resumed_from_its_portable_state_alone_is_the_run_never_stopped(
    tmp_path, method, stop, firsts
):
    """Every step is in one chunk: one ends at each multiple of CHUNK and at each checkpoint
    (1,300 and the stop), and nothing else holds actions."""
    straight = config(tmp_path / "straight", method=method)
    Trainer(straight).run()
    cfg = config(tmp_path / "stopped", method=method)
    (replay,) = train_to([cfg], stop)
    folder = cfg.run_dir() / portable.DIR
    files = sorted(p.name for p in folder.iterdir())
    assert files == [*(f"chunk_{i:09d}.xz" for i in firsts), "index.json", "state.pt.xz"]
    state, _ = portable.load(cfg.run_dir(), 1, cfg.task, cfg.seed)
    assert state["experience"]["actions"].numel() == 0
    carry(cfg.run_dir())
    payload, rebuilt = portable.load(cfg.run_dir(), cfg.buffer_size, cfg.task, cfg.seed)
    assert same(payload["replay"], replay)  # the rebuilt buffer, bit for bit
    assert rebuilt.starts_set == 0 and rebuilt.differed == {"obs": 0, "reward": 0}
    resumed = run_cli("train", "--resume", str(cfg.run_dir()), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_metrics(straight.run_dir(), cfg.run_dir())
    assert same(
        checkpoint.load(straight.run_dir())["agent"], checkpoint.load(cfg.run_dir())["agent"]
    )
    summaries = [json.loads((c.run_dir() / "summary.json").read_text()) for c in (straight, cfg)]
    for s in summaries:
        del s["time_seconds"], s["overhead_fraction"]
    assert summaries[0] == summaries[1]
    assert not (cfg.run_dir() / portable.DIR).exists()  # a finished run is read from its records
    entry = json.loads((cfg.run_dir() / "provenance.json").read_text())[-1]
    assert entry["from_step"] == stop and entry["rebuilt_from_portable"]["episodes"] == 1 + (
        stop // 1_000
    )


@pytest.mark.slow
def test_an_ensemble_member_and_a_buffer_smaller_than_the_run_rebuild_exactly(tmp_path):
    """Two members trained together; one holds only its last 1,500 transitions, which is all
    its rebuild re-simulates into the buffer."""
    cfgs = [config(tmp_path, seed=s, buffer_size=b) for s, b in ((0, 10_000), (1, 1_500))]
    replays = train_to(cfgs, 2_300)
    for cfg, replay in zip(cfgs, replays):
        carry(cfg.run_dir())
        payload, _ = portable.load(cfg.run_dir(), cfg.buffer_size, cfg.task, cfg.seed)
        assert same(payload["replay"], replay)
    assert replays[1]["size"] == 1_500


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A FGSF run stopped at 1,300 steps, carried without its full checkpoints."""
    mp = pytest.MonkeyPatch()
    mp.setattr(portable, "CHUNK_STEPS", CHUNK)
    cfg = config(tmp_path_factory.mktemp("portable"), method="fgsf")
    train_to([cfg], 1_300)
    mp.undo()
    carry(cfg.run_dir())
    return cfg.run_dir()


def digest_of(run_dir: Path) -> dict[str, str]:
    return {
        str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def entry(folder: Path, number: int) -> dict:
    """The index's entry of chunk ``number`` (``"state"``: of the state file)."""
    index = json.loads((folder / "index.json").read_text())
    return index["state"] if number == "state" else index["chunks"][number]


def rewrite_chunk(folder: Path, number: int, change) -> None:
    """Rewrites chunk ``number`` through ``change(arrays)`` and its hash in the index, so that
    only the rebuild's own checks can find what changed."""
    name = entry(folder, number)["file"]
    data = portable._unpack(name, (folder / name).read_bytes())
    change(data)
    blob = portable._pack(data)
    (folder / name).write_bytes(blob)
    index = json.loads((folder / "index.json").read_text())
    index["chunks"][number]["sha256"] = hashlib.sha256(blob).hexdigest()
    (folder / "index.json").write_text(json.dumps(index))


def truncate(folder: Path) -> None:
    path = folder / entry(folder, 1)["file"]
    path.write_bytes(path.read_bytes()[:-100])


def flip(folder: Path) -> None:
    path = folder / entry(folder, "state")["file"]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def drop_first_episode(folder: Path) -> None:
    def change(data: dict[str, np.ndarray]) -> None:
        count = int(data["length"][0]) // 100
        for k in portable._COLUMNS:
            data[k] = data[k][count:] if k == "marks" else data[k][1:]

    rewrite_chunk(folder, 1, change)  # the chunk of steps 500-999 holds episode 0's record


def nudge_an_action(folder: Path) -> None:
    def change(data: dict[str, np.ndarray]) -> None:
        data["actions"][250, 0] = np.nextafter(data["actions"][250, 0], np.float32(2))

    rewrite_chunk(folder, 0, change)


def other_format(folder: Path) -> None:
    index = json.loads((folder / "index.json").read_text())
    index["format"] = "fgsf-portable-0"
    (folder / "index.json").write_text(json.dumps(index))


def other_run(folder: Path) -> None:
    run = folder.parent
    cfg = json.loads((run / "config.json").read_text())
    cfg["seed"] = 1
    (run / "config.json").write_text(json.dumps(cfg))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (truncate, r"chunk_000000500.xz: the chunk of steps 500\+ is damaged or truncated"),
        (flip, r"state.pt.xz: the state file is damaged or truncated"),
        (
            lambda f: (f / "chunk_000000000.xz").unlink(),
            r"chunk_000000000.xz: the chunk .* missing",
        ),
        (
            drop_first_episode,
            r"the episode that starts at step 0 is missing \(the next one starts at 1,000\)",
        ),
        (nudge_an_action, r"episode that starts at step 0 parts from its record by step 300"),
        (
            other_format,
            r"format 'fgsf-portable-0'; this fgsf reads 'fgsf-portable-1' and 'fgsf-portable-2'",
        ),
        (other_run, r"portable state of cartpole-balance seed 0, not of this run"),
    ],
    ids=["truncated", "flipped", "missing-chunk", "missing-start", "physics", "format", "run"],
)
def test_a_damaged_or_foreign_portable_state_is_refused_by_name_and_nothing_changes(
    stopped_run, tmp_path, damage, message
):
    run_dir = tmp_path / "cartpole-balance" / "fgsf" / "seed0"
    shutil.copytree(stopped_run, run_dir)
    damage(run_dir / portable.DIR)
    if damage is other_run:  # the run directory of seed 1 holding seed 0's portable state
        run_dir = run_dir.rename(run_dir.with_name("seed1"))
    before = digest_of(run_dir)
    result = run_cli("train", "--resume", str(run_dir), "--no-progress")
    assert result.returncode == 2, result.stderr
    assert re.search(message, result.stderr), result.stderr
    assert digest_of(run_dir) == before


@pytest.mark.slow
def test_a_run_checkpointed_before_portable_states_gets_one_and_resumes_exactly(tmp_path):
    """``fgsf portable`` on a format-5 checkpoint (the experience log and the episode's start
    physics taken out of a format-6 one, as fgsf 0.2.0 wrote it) re-simulates the run."""
    straight = config(tmp_path / "straight")
    Trainer(straight).run()
    cfg = config(tmp_path / "old")
    train_to([cfg], 1_300)
    old = checkpoint.load(cfg.run_dir())
    for key in ("experience", "episode_start_physics", "episode_digests", "episode_marks"):
        del old[key]
    shutil.rmtree(cfg.run_dir() / "checkpoints")
    shutil.rmtree(cfg.run_dir() / portable.DIR)
    checkpoint.save(cfg.run_dir(), 1_300, {**old, "format": "fgsf-train-5"})
    made = run_cli("portable", str(cfg.run_dir()), "--no-progress")
    assert made.returncode == 0 and "portable state of step 1,300 written" in made.stdout
    carry(cfg.run_dir())
    resumed = run_cli("train", "--resume", str(cfg.run_dir()), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_metrics(straight.run_dir(), cfg.run_dir())


def as_format_1(folder: Path) -> None:
    """Rewrites a portable state as fgsf 0.3.0 wrote it: chunks of exactly CHUNK steps,
    ``chunk_NNNNNN.npz`` by zlib, and the steps since them (the chunk a stop cut short) in the
    experience of an uncompressed ``state.pt``."""
    index = json.loads((folder / "index.json").read_text())
    state = torch.load(
        io.BytesIO(lzma.decompress((folder / index["state"]["file"]).read_bytes())),
        weights_only=True,
    )
    *full, cut = index["chunks"]
    written = list(folder.iterdir())
    assert all(c["steps"] == CHUNK for c in full) and cut["steps"] < CHUNK
    chunks = []
    for number, c in enumerate(full):
        buf = io.BytesIO()
        np.savez_compressed(buf, **portable._unpack(c["file"], (folder / c["file"]).read_bytes()))
        name = f"chunk_{number:06d}.npz"
        (folder / name).write_bytes(buf.getvalue())
        chunks.append({**c, "file": name, "sha256": hashlib.sha256(buf.getvalue()).hexdigest()})
    tail = portable._unpack(cut["file"], (folder / cut["file"]).read_bytes())
    state["experience"] = {
        **state["experience"],
        "chunks": chunks,
        "actions": torch.from_numpy(tail.pop("actions")),
        "episodes": {
            k: torch.from_numpy(v.astype(np.int64) if v.dtype == np.uint32 else v)
            for k, v in tail.items()
        },
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    for path in written:
        path.unlink()
    (folder / "state.pt").write_bytes(buf.getvalue())
    index = {
        "format": "fgsf-portable-1",
        "step": index["step"],
        "state": {"file": "state.pt", "sha256": hashlib.sha256(buf.getvalue()).hexdigest()},
        "chunks": chunks,
    }
    (folder / "index.json").write_text(json.dumps(index))


@pytest.mark.slow
def test_a_portable_state_of_format_1_resumes_exactly_and_goes_on_in_format_2(tmp_path):
    """The states committed before format 2 (the headline's runs) still resume: a run stopped
    at 1,300, rewritten in format 1, rebuilds its replay bit for bit; it goes on to 2,000, where
    it writes format 2 beside its old chunks and drops the old state file; stopped again and
    carried, it finishes as the run never stopped."""
    straight = config(tmp_path / "straight")
    Trainer(straight).run()
    cfg = config(tmp_path / "old")
    (replay,) = train_to([cfg], 1_300)
    carry(cfg.run_dir())
    folder = cfg.run_dir() / portable.DIR
    as_format_1(folder)
    assert same(
        portable.load(cfg.run_dir(), cfg.buffer_size, cfg.task, cfg.seed)[0]["replay"], replay
    )
    train_to([cfg], 2_000, resume=True)
    carry(cfg.run_dir())
    assert json.loads((folder / "index.json").read_text())["format"] == "fgsf-portable-2"
    assert sorted(p.name for p in folder.iterdir()) == [
        "chunk_000000.npz",
        "chunk_000001.npz",
        *(f"chunk_{i:09d}.xz" for i in (1_000, 1_500)),  # the old tail in the first
        "index.json",
        "state.pt.xz",
    ]
    resumed = run_cli("train", "--resume", str(cfg.run_dir()), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert_same_metrics(straight.run_dir(), cfg.run_dir())


@pytest.mark.slow
def test_a_study_stopped_on_time_goes_on_from_its_portable_states_alone(tmp_path):
    """Stopped by --stop-at (exit 75) part way, its checkpoints left behind, the study's rerun
    resumes both runs from their portable states, goes on and stops on time again; nothing goes
    to lost/ and no row is lost or repeated. The runs are of 10^6 steps, which no CPU here
    finishes in the half minute each stop leaves them (a study starts stopping 90 s early)."""
    out, toml = tmp_path / "study", tmp_path / "tiny.toml"
    settings = {**TINY, "checkpoint_every": 6_000, "log_every": 500, "eval_every": 3_000}
    overrides = "\n".join(
        f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}"
        for k, v in settings.items()
        if k not in ("task", "steps", "torch_threads")
    )
    toml.write_text(
        'name = "tiny"\nmethods = ["sac"]\ntasks = ["cartpole-balance"]\nseeds = 2\n'
        f"steps = 1000000\n[overrides]\n{overrides}\n"
    )
    flags = ["study", str(toml), "--out", str(out), "--workers", "2", "--no-progress"]
    reached = {}
    for attempt in (1, 2):
        t0 = time.monotonic()
        stopped = run_cli(*flags, "--stop-at", "+120s", timeout=600)
        assert stopped.returncode == STOPPED_ON_TIME, stopped.stderr
        assert time.monotonic() - t0 < 120 and "stopped on time" in stopped.stderr
        runs = sorted(p.parent for p in out.rglob("seed*/config.json"))
        assert len(runs) == 2 and not (out / "lost").exists()
        for run_dir in runs:
            step = portable.step_of(run_dir)
            assert step == checkpoint.latest_step(run_dir) > reached.get(run_dir, 0)
            reached[run_dir] = step
            steps = np.loadtxt(run_dir / "metrics.csv", delimiter=",", skiprows=1, usecols=0)
            assert steps.tolist() == list(range(500, step // 500 * 500 + 1, 500))
            last = json.loads((run_dir / "provenance.json").read_text())[-1]
            assert ("rebuilt_from_portable" in last) == (attempt == 2)
            carry(run_dir)  # to the next machine: no full checkpoints


def test_stop_at_reads_offsets_clock_times_and_dates_and_refuses_the_past():
    now = 1_800_000_000.0  # 2027-01-15 08:00 UTC
    assert parse_stop_at("+90s", now) == now + 90
    assert parse_stop_at("+2h", now) == now + 7_200
    clock = parse_stop_at("07:59", now)
    assert now < clock <= now + 86_400
    for bad, why in [
        ("soon", r"give \+90s"),
        ("24:00", "not a time of day"),
        ("2020-01-01", "passed"),
    ]:
        with pytest.raises(ValueError, match=why):
            parse_stop_at(bad, now)
    deadline = Deadline(time.time() + 100, margin=30)
    assert not deadline.due()
    deadline.measured(40)  # a stop that took 40 s: twice that, with the margin, is past it
    assert deadline.due()


def test_a_stop_at_that_has_passed_is_refused_before_any_work(tmp_path):
    result = run_cli("train", "--out", str(tmp_path / "runs"), "--stop-at", "2020-01-01T00:00")
    assert result.returncode == 2 and "that moment has passed" in result.stderr
    assert not (tmp_path / "runs").exists()


def test_the_portable_state_loads_without_unpickling(tmp_path):
    """The state file is read with weights_only: an object that would run code is refused by
    name."""

    class Evil:
        def __reduce__(self):
            return (print, ("this must never run",))

    folder = tmp_path / "run" / portable.DIR
    folder.mkdir(parents=True)
    buf = io.BytesIO()
    torch.save({"format": checkpoint.FORMAT, "evil": Evil()}, buf)
    blob = lzma.compress(buf.getvalue())
    (folder / "state.pt.xz").write_bytes(blob)
    index = {
        "format": portable.FORMAT,
        "step": 0,
        "state": {"file": "state.pt.xz", "sha256": hashlib.sha256(blob).hexdigest()},
        "chunks": [],
    }
    (folder / "index.json").write_text(json.dumps(index))
    with pytest.raises(portable.PortableError, match="state.pt.xz cannot be read"):
        portable.load(tmp_path / "run", 100, "cartpole-balance", 0)


@pytest.mark.slow
def test_a_reset_that_comes_out_other_here_is_started_from_its_stored_physics(
    tmp_path, monkeypatch
):
    """Another CPU's BLAS kernel can turn the task's random start into other bits: here every
    reset is nudged by one ULP, as such a kernel would. The rebuild sees each start differ,
    sets the stored one, and gives back the replay bit for bit."""
    cfg = config(tmp_path, steps=2_300)
    (replay,) = train_to([cfg], 2_300)
    carry(cfg.run_dir())
    reset = DMCEnv.reset

    def nudged(self: DMCEnv) -> np.ndarray:
        reset(self)
        physics = self.physics_state()
        physics[0] = np.nextafter(physics[0], np.inf)
        return self.restart_from(physics)

    monkeypatch.setattr(DMCEnv, "reset", nudged)
    payload, rebuilt = portable.load(cfg.run_dir(), cfg.buffer_size, cfg.task, cfg.seed)
    assert rebuilt.starts_set == rebuilt.episodes == 3
    assert same(payload["replay"], replay)


REBUILD = """
import hashlib, json, sys
from pathlib import Path
from fgsf.rl import portable
state, rebuilt = portable.load(Path(sys.argv[1]), 4000, "quadruped-walk", 0, progress=False)
replay = state["replay"]
fields = sorted(k for k in replay if k != "size")
digest = hashlib.sha256(b"".join(replay[k].numpy().tobytes() for k in fields))
print(json.dumps({"replay": digest.hexdigest(), **rebuilt.as_provenance()}))
"""


@pytest.mark.slow
def test_a_rebuild_under_another_blas_kernel_gives_back_the_same_replay(tmp_path):
    """The quadruped's reset normalises a random quaternion through OpenBLAS, whose kernel is
    chosen at run time (OPENBLAS_CORETYPE forces one): four episodes of random actions, written
    under one kernel and rebuilt under others. Where a reset comes out other, the stored start
    is set; the physics, observations and rewards then agree bit for bit. (On the AMD EPYC with
    AVX-512 here, Prescott's and SkylakeX's kernels moved 2 of 6 starts written under
    Haswell's.)"""
    env = DMCEnv("quadruped-walk", 0)
    experience = portable.Experience(env.act_dim, len(env.physics_state()))
    episode = Episode(env)
    actions = np.random.default_rng(0).uniform(-1, 1, (4_000, env.act_dim)).astype(np.float32)
    for t, action in enumerate(actions, start=1):
        experience.step(episode, action, t)
    experience.flush(tmp_path / portable.DIR)
    state = {
        "format": checkpoint.FORMAT,
        "config": {"task": "quadruped-walk", "seed": 0},
        "step": 4_000,
        **episode.state_dict(),
        "experience": experience.state_dict(),
    }
    portable.write(tmp_path, state)
    results = {}
    for kernel in ("Haswell", "Prescott", "SkylakeX"):
        env_vars = {**os.environ, "OPENBLAS_CORETYPE": kernel}
        done = subprocess.run(
            [sys.executable, "-c", REBUILD, str(tmp_path)],
            capture_output=True,
            text=True,
            env=env_vars,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr
        results[kernel] = json.loads(done.stdout)
    assert len({r["replay"] for r in results.values()}) == 1, results
    assert all(r["differed"] == {"obs": 0, "reward": 0} for r in results.values())


@pytest.mark.slow
def test_a_finished_run_drops_its_portable_state_and_an_extension_says_how_to_remake_it(
    tmp_path,
):
    cfg = config(tmp_path, steps=1_300)
    Trainer(cfg).run()
    assert not (cfg.run_dir() / portable.DIR).exists()
    extended = run_cli("train", "--resume", str(cfg.run_dir()), "--steps", "1600")
    assert extended.returncode == 0, extended.stderr
    assert f"writes none as it goes on; make one with fgsf portable {cfg.run_dir()}" in (
        extended.stderr
    )
    assert not (cfg.run_dir() / portable.DIR).exists()
    made = run_cli("portable", str(cfg.run_dir()), "--no-progress")
    assert made.returncode == 0, made.stderr
    assert portable.step_of(cfg.run_dir()) == 1_600
