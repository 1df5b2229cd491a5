"""fgsf.scrub_ from Python: statistics, determinism, the torch path, bad input, the GIL.

Statistical bounds are 5 standard errors of the estimate (false-alarm probability below 1e-6
for correct noise); seeds are fixed, so every run checks the same draws.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import scipy.stats
import torch

import fgsf
from fgsf.kernels import scrub_rows_torch_, scrub_torch_

LEVELS = np.array([0.0, 1e-6, 1e-3, 1.0, 1e3], dtype=np.float32)
M = 100_000  # draws per level


def levels_buffer() -> torch.Tensor:
    return torch.from_numpy(np.tile(LEVELS, M))


def expected_std(f, lam, sigma=1.0, damping=1e-8, power=-0.25, max_std=None, law="absolute"):
    """The absolute law's std (the tests of the relative law are in test_law.py)."""
    s = (lam * sigma**2) ** 0.25 * (np.float64(f) + np.float32(damping)) ** power
    return np.minimum(s, max_std) if max_std is not None else s


def check_moments(noise: np.ndarray, std: np.ndarray) -> None:
    per_level = noise.reshape(M, len(LEVELS)).astype(np.float64)
    mean, var = per_level.mean(axis=0), per_level.var(axis=0, ddof=1)
    assert np.all(np.abs(mean) < 5 * std / np.sqrt(M)), (mean, std)
    assert np.all(np.abs(var / std**2 - 1) < 5 * np.sqrt(2 / M)), (var, std**2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"law": "absolute"},
        {"law": "absolute", "sigma": 2.0, "damping": 1e-4},
        {"law": "absolute", "power": -0.5},
        {"law": "absolute", "max_std": 0.01},
    ],
)
def test_noise_follows_the_fisher(kwargs):
    lam = 5e-7
    params = torch.zeros(len(LEVELS) * M)
    fgsf.scrub_(params, levels_buffer(), lam, seed=3, **kwargs)
    check_moments(params.numpy(), expected_std(LEVELS, lam, **kwargs))


def test_torch_path_agrees_in_distribution():
    lam, kwargs = 1e-3, {"law": "absolute", "damping": 1e-6, "max_std": 0.5}
    std = np.tile(expected_std(LEVELS, lam, **kwargs), M)
    native, torch_path = torch.zeros(len(std)), torch.zeros(len(std))
    t1 = fgsf.scrub_(native, levels_buffer(), lam, seed=1, **kwargs)
    t2 = scrub_torch_(torch_path, levels_buffer(), lam, seed=1, **kwargs)
    assert t1 == pytest.approx(t2, rel=1e-12)
    for noise in (native, torch_path):
        check_moments(noise.numpy(), std[: len(LEVELS)])
    # The standardised noise of the two implementations: the same distribution (KS two-sample).
    result = scipy.stats.ks_2samp(native.numpy() / std, torch_path.numpy() / std)
    assert result.pvalue > 1e-4, result


def test_returns_float64_trace():
    g = torch.rand(10_001) * 1e6
    assert fgsf.scrub_(torch.zeros_like(g), g, 1e-9, seed=0) == pytest.approx(
        float(g.double().sum()), rel=1e-13
    )


def test_zero_lam_is_bit_for_bit_identity():
    params = torch.tensor([-0.0, 0.0, float("nan"), 1.5, 1e-40])
    before = params.clone()
    fgsf.scrub_(params, torch.ones(5), 0.0, seed=0)
    assert torch.equal(params.view(torch.int32), before.view(torch.int32))


def test_numpy_arrays_any_shape_in_place():
    params = np.zeros((30, 7), dtype=np.float32)
    g = np.ones((30, 7), dtype=np.float32)
    fgsf.scrub_(params, g, 1e-4, seed=5)
    t = torch.zeros(30, 7)
    fgsf.scrub_(t, torch.ones(30, 7), 1e-4, seed=5)
    assert np.array_equal(params, t.numpy()) and params.std() > 0


def test_seeded_generator_replays():
    g = torch.rand(5000)

    def draw():
        p = torch.zeros(5000)
        fgsf.scrub_(p, g, 1e-3)
        return p

    fgsf.manual_seed(123)
    a, b = draw(), draw()
    assert not torch.equal(a, b)
    fgsf.manual_seed(123)
    assert torch.equal(draw(), a)
    state = fgsf.get_rng_state()
    c = draw()
    fgsf.set_rng_state(state)
    assert torch.equal(draw(), c)


DIGEST_SCRIPT = """
import hashlib, sys, torch, fgsf
torch.set_num_threads(int(sys.argv[1]))
p = torch.zeros(300_007); g = torch.rand(300_007, generator=torch.Generator().manual_seed(0))
fgsf.scrub_(p, g, 1e-4, seed=77)
f = fgsf.DiagonalFisher(p.numel(), decay=0.9)
for s in range(3):
    f.update_scrub_(g * (s + 1), p, 1e-5, seed=s)
print(hashlib.sha256(p.numpy().tobytes() + f.fisher.numpy().tobytes()).hexdigest())
"""


def test_bit_identical_for_any_thread_count():
    digests = set()
    for rayon, torch_threads in [(1, 1), (2, 1), (2, 2), (1, 2)]:
        env = {**os.environ, "RAYON_NUM_THREADS": str(rayon)}
        out = subprocess.run(
            [sys.executable, "-c", DIGEST_SCRIPT, str(torch_threads)],
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
        digests.add(out.stdout.strip())
    assert len(digests) == 1, digests


def test_set_num_threads_in_process():
    g = torch.rand(200_000)
    results = []
    for threads in (1, 2):
        fgsf.set_num_threads(threads)
        assert fgsf.get_num_threads() == threads
        p = torch.zeros_like(g)
        fgsf.scrub_(p, g, 1e-3, seed=8)
        results.append(p)
    assert torch.equal(*results)
    with pytest.raises(ValueError, match="threads"):
        fgsf.set_num_threads(0)


# --- bad input: a clear error naming the argument, and params untouched -------------------


def _storage_views():
    buf = torch.ones(20)
    return buf[:10], buf[5:15]


BAD = (
    [
        ("numel", lambda: (torch.zeros(10), torch.ones(11)), {}, ValueError, "grads_sq has 11"),
        (
            "dtype",
            lambda: (torch.zeros(10), torch.ones(10, dtype=torch.float64)),
            {},
            TypeError,
            "grads_sq must be float32",
        ),
        (
            "params dtype",
            lambda: (torch.zeros(10, dtype=torch.float16), torch.ones(10)),
            {},
            TypeError,
            "params must be float32",
        ),
        (
            "numpy float64",
            lambda: (np.zeros(10), np.ones(10, np.float32)),
            {},
            TypeError,
            "params must be float32",
        ),
        (
            "non-contiguous",
            lambda: (torch.zeros(20)[::2], torch.ones(10)),
            {},
            ValueError,
            "params must be contiguous",
        ),
        ("same tensor", lambda: (lambda t: (t, t))(torch.ones(10)), {}, ValueError, "share memory"),
        ("two views", _storage_views, {}, ValueError, "share memory"),
        (
            "read-only",
            lambda: (
                (lambda a: (a.setflags(write=False), a)[1])(np.zeros(10, np.float32)),
                np.ones(10, np.float32),
            ),
            {},
            ValueError,
            "params is read-only",
        ),
        (
            "device",
            lambda: (torch.zeros(10), torch.ones(10, device="meta")),
            {},
            ValueError,
            "grads_sq is on meta",
        ),
        (
            "type",
            lambda: ([0.0] * 10, torch.ones(10)),
            {},
            TypeError,
            "params must be a torch.Tensor",
        ),
        (
            "nan entry",
            lambda: (torch.zeros(10), torch.tensor([1.0] * 9 + [float("nan")])),
            {},
            ValueError,
            "grads_sq must be finite and non-negative, got nan at flat index 9",
        ),
        (
            "inf entry",
            lambda: (torch.zeros(10), torch.tensor([float("inf")] + [1.0] * 9)),
            {},
            ValueError,
            "at flat index 0",
        ),
        (
            "negative entry",
            lambda: (torch.zeros(10), torch.tensor([1.0] * 4 + [-1e-3] + [1.0] * 5)),
            {},
            ValueError,
            "got -0.001",
        ),
    ]
    + [
        (
            f"{name}={value}",
            lambda: (torch.zeros(10), torch.ones(10)),
            {name: value},
            ValueError,
            name,
        )
        for name, value in [
            ("lam", -1.0),
            ("lam", float("nan")),
            ("lam", float("inf")),
            ("sigma", -1.0),
            ("sigma", float("nan")),
            ("sigma", float("inf")),
            ("damping", -1e-8),
            ("damping", float("nan")),
            ("damping", float("inf")),
            ("max_std", 0.0),
            ("max_std", -0.1),
            ("power", 1.0),
        ]
    ]
    + [
        ("lam type", lambda: (torch.zeros(10), torch.ones(10)), {"lam": "big"}, TypeError, "lam"),
        ("seed type", lambda: (torch.zeros(10), torch.ones(10)), {"seed": 1.5}, TypeError, "seed"),
    ]
)


def _cases():
    """Every bad input through the native path, and the tensor ones through the torch path too."""
    for name, make, kwargs, exc, message in BAD:
        paths = ["native"]
        if all(isinstance(x, torch.Tensor) for x in make()):
            paths.append("torch")
        for path in paths:
            yield pytest.param(make, kwargs, exc, message, path, id=f"{path}-{name}")


@pytest.mark.parametrize("make,kwargs,exc,message,path", list(_cases()))
def test_bad_input_is_refused_and_params_untouched(make, kwargs, exc, message, path):
    params, grads_sq = make()
    before = (
        params.clone()
        if isinstance(params, torch.Tensor)
        else (params.copy() if isinstance(params, np.ndarray) else list(params))
    )
    kwargs = {"lam": 1e-3, "seed": 0, **kwargs}
    scrub = fgsf.scrub_ if path == "native" else scrub_torch_
    with pytest.raises(exc, match=message.replace("(", r"\(")):
        scrub(params, grads_sq, **kwargs)
    if isinstance(params, torch.Tensor) and params.device.type == "cpu":
        assert torch.equal(params, before)
    elif isinstance(params, np.ndarray):
        assert np.array_equal(params, before)


def test_native_module_refuses_bad_arrays_itself():
    """Called directly, the extension still checks what reaches it."""
    from fgsf import _native

    law = fgsf.ScrubOptions(law="absolute")
    buf = np.zeros(20, np.float32)
    with pytest.raises(ValueError, match="share memory"):
        _native.scrub_(buf[:10], buf[5:15], 1e-3, law, [], 0, False)
    with pytest.raises(TypeError, match="params must be a 1-D float32"):
        _native.scrub_(np.zeros(10), np.zeros(10, np.float32), 1e-3, law, [], 0, False)
    ro = np.zeros(10, np.float32)
    ro.setflags(write=False)
    with pytest.raises(ValueError, match="read-only"):
        _native.scrub_(ro, np.ones(10, np.float32), 1e-3, law, [], 0, False)
    with pytest.raises(ValueError, match="contiguous"):
        _native.scrub_(
            np.zeros(20, np.float32)[::2], np.ones(10, np.float32), 1e-3, law, [], 0, False
        )


def test_native_module_reads_the_law_by_attribute_and_names_a_missing_one():
    """The kernels take the law as one object (its attributes, as ``ScrubOptions`` has them):
    one without ``power``, or with a ``power`` that is not a number, is refused naming it."""
    from fgsf import _native

    class NoPower:
        sigma, damping, max_std, relative = 1.0, 1e-8, None, None

    class TextPower(NoPower):
        power = "-0.25"

    with pytest.raises(AttributeError, match="power"):
        _native.check_options(1e-3, NoPower())
    with pytest.raises(TypeError, match="power"):
        _native.check_options(1e-3, TextPower())
    _native.check_options(1e-3, fgsf.ScrubOptions())
    with pytest.raises(ValueError, match="sigma"):
        _native.check_options(1e-3, fgsf.ScrubOptions(sigma=-1.0))


def test_gil_is_released_during_a_long_scrub():
    n = 20_000_000
    params, g = torch.zeros(n), torch.rand(n)
    fgsf.set_num_threads(1)
    done = threading.Event()
    span = {}

    def work():
        span["start"] = time.perf_counter()
        fgsf.scrub_(params, g, 1e-6, seed=0)
        span["end"] = time.perf_counter()
        done.set()

    ticks = []
    worker = threading.Thread(target=work)
    worker.start()
    while not done.is_set():
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    worker.join()
    inside = [t for t in ticks if span["start"] < t < span["end"]]
    duration = span["end"] - span["start"]
    # Held GIL: no tick inside the call. Released: ticks about every millisecond throughout.
    assert len(inside) >= 5, (len(inside), duration)
    gaps = np.diff([span["start"], *inside, span["end"]])
    assert gaps.max() < duration / 2, (gaps.max(), duration)


# --- an ensemble's [K, P] buffers in one call ------------------------------------------------


def _rows(k=4, p=70_000, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(k, p, generator=g), torch.rand(k, p, generator=g) ** 4


@pytest.mark.parametrize("law", [{}, {"law": "relative", "floor": 1e-3, "samples": 1e6}])
def test_each_row_is_scrubbed_as_a_single_run_with_its_seed(law):
    """Row k with lam[k] and seeds[k] gets exactly scrub_'s noise on that row alone, bit for
    bit, statistics included; lam 0 leaves its row untouched."""
    params, fisher = _rows()
    lams, seeds, segments = [5e-7, 0.0, 5e-5, 1e-3], [3, 4, 5, 6], [1000, 20_000, 70_000]
    batched = params.clone()
    stats = fgsf.scrub_rows_(batched, fisher, lams, seeds=seeds, segments=segments, **law)
    assert torch.equal(batched[1], params[1])
    for k in range(4):
        alone = params[k].clone()
        one = fgsf.scrub_(
            alone, fisher[k].clone(), lams[k], seed=seeds[k], segments=segments, stats=True, **law
        )
        assert torch.equal(batched[k], alone), k
        assert (one.trace, one.capped, one.energy) == (
            stats[k].trace,
            stats[k].capped,
            stats[k].energy,
        )
        assert np.array_equal(one.histogram, stats[k].histogram)


def test_rows_take_the_package_generator_streams_in_order():
    params, fisher = _rows(k=3, p=100)
    fgsf.manual_seed(9)
    batched = params.clone()
    fgsf.scrub_rows_(batched, fisher, 1e-3)
    fgsf.manual_seed(9)
    for k in range(3):
        alone = params[k].clone()
        fgsf.scrub_(alone, fisher[k].clone(), 1e-3)
        assert torch.equal(batched[k], alone)


@pytest.mark.parametrize(
    "poison,message",
    [
        ({"row": 2, "entry": float("nan")}, "row 2: grads_sq must be finite and non-negative"),
        ({"lams": [1e-3, -1.0, 1e-3]}, "row 1: lam must be finite and >= 0"),
        ({"lams": [1e-3, 1e-3]}, "lam has 2 entries for 3 rows"),
        ({"seeds": [1, 2]}, "seeds has 2 entries for 3 rows"),
        ({"shape": (3, 50, 2)}, "params must be [K, P]"),
    ],
)
def test_a_bad_row_leaves_every_row_untouched(poison, message):
    params, fisher = _rows(k=3, p=100)
    if "row" in poison:
        fisher[poison["row"], 17] = poison["entry"]
    lams = poison.get("lams", [1e-3] * 3)
    target = params.clone() if "shape" not in poison else params.clone().view(poison["shape"])
    grads = fisher if "shape" not in poison else fisher.view(poison["shape"])
    before = target.clone()
    with pytest.raises(ValueError, match=re.escape(message)):
        fgsf.scrub_rows_(target, grads, lams, seeds=poison.get("seeds"))
    assert torch.equal(target, before)


def test_the_torch_rows_path_matches_its_single_path():
    params, fisher = _rows(k=3, p=500)
    batched = params.clone()
    scrub_rows_torch_(batched, fisher, [1e-3, 0.0, 1e-2], [1, 2, 3], law="relative")
    for k, (lam, seed) in enumerate([(1e-3, 1), (0.0, 2), (1e-2, 3)]):
        alone = params[k].clone()
        scrub_torch_(alone, fisher[k].clone(), lam, seed=seed, law="relative")
        assert torch.equal(batched[k], alone)
    fisher[2, 3] = -1.0
    before = batched.clone()
    with pytest.raises(ValueError, match="row 2: grads_sq must be finite and non-negative"):
        scrub_rows_torch_(batched, fisher, [1e-3] * 3, [1, 2, 3])
    assert torch.equal(batched, before)
