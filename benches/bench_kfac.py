"""The K-FAC factor root, fgsf (faer, Rust) against numpy.linalg.eigh, side by side.

    python benches/bench_kfac.py [--sizes 64 256 1024] [--repeats 5]

Both compute (M + γI)^(-1/4) = U diag((s + γ)^(-1/4)) Uᵀ of the same float64 matrices (means
of 256 outer products, like K-FAC's A), on one thread: faer runs sequentially, and numpy's
BLAS/LAPACK is held to one thread through OPENBLAS_NUM_THREADS/OMP_NUM_THREADS, set here
before numpy loads. Reports the median time of each and their ratio.
"""

from __future__ import annotations

import os

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from fgsf import _native  # noqa: E402


def numpy_root(m: np.ndarray, damping: float) -> np.ndarray:
    s, u = np.linalg.eigh(m)
    return (u * (np.maximum(s, 0.0) + damping) ** -0.25) @ u.T


def median_seconds(f, repeats: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    print("| n | fgsf (faer) ms | numpy eigh ms | numpy / fgsf | max abs difference |")
    print("|---|---|---|---|---|")
    for n in args.sizes:
        a = rng.uniform(-0.5, 0.5, (256, n))
        m = a.T @ a / 256
        ours, theirs = _native.kfac_root(m, 1e-4), numpy_root(m, 1e-4)
        t_ours = median_seconds(lambda: _native.kfac_root(m, 1e-4), args.repeats)
        t_np = median_seconds(lambda: numpy_root(m, 1e-4), args.repeats)
        print(
            f"| {n} | {1e3 * t_ours:.2f} | {1e3 * t_np:.2f} | {t_np / t_ours:.2f}× | "
            f"{np.abs(ours - theirs).max():.1e} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
