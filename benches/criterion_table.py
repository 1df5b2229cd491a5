"""Prints the criterion results of `cargo bench --bench scrub` as a table of ns per element.

python benches/criterion_table.py [target/criterion]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "target/criterion") / "diagonal"
    rows: dict[str, dict[int, float]] = {}
    for estimates in sorted(root.glob("*/*/new/estimates.json")):
        kernel, n = estimates.parts[-4], int(estimates.parts[-3])
        median_ns = json.loads(estimates.read_text())["median"]["point_estimate"]
        rows.setdefault(kernel, {})[n] = median_ns / n
    if not rows:
        sys.exit(f"no criterion results under {root}; run `cargo bench --bench scrub` first")
    sizes = sorted({n for r in rows.values() for n in r})
    print("| kernel | " + " | ".join(f"n = {n:,}" for n in sizes) + " |")
    print("|---" * (len(sizes) + 1) + "|")
    for kernel, r in rows.items():
        print(f"| {kernel} | " + " | ".join(f"{r[n]:.2f}" if n in r else "–" for n in sizes) + " |")


if __name__ == "__main__":
    main()
