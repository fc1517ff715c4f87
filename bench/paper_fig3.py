"""paper-fig3 to rest under Radau, whole, and how much its numbers move with the host's
floating point (issue 20): the full run the test suite no longer makes.

    python bench/paper_fig3.py [--variants default,haswell,...] [--rounds 1] [--json FILE]

Each variant runs ``zswarm simulate scenarios/paper-fig3.toml --integrator radau
--sign-layer 0.2`` as a process of its own, with one environment change:

* ``default``: the environment as it is;
* ``threads1``: OPENBLAS_NUM_THREADS=1 (one BLAS thread against the default pool);
* ``haswell``, ``skylakex``, ``zen``, ``sandybridge``, ``prescott``: OPENBLAS_CORETYPE, the
  BLAS kernel another CPU would get (numpy's and scipy's OpenBLAS both read it);
* ``avx2``: NPY_DISABLE_CPU_FEATURES of the AVX-512 groups, numpy's own SIMD loops (cos,
  arctan2, ...) as on a CPU without AVX-512.

Per run: the wall time, the simulated time of rest (``at_rest_from``), the verdict, the
closest pair, and the final sorted pair distances' largest difference from the first
variant's (the final shape; robots are labelled, so pair (i, j) is compared with pair (i, j)).
Variants are interleaved round robin over ``--rounds`` so that the host's drift spreads over
all of them. Numbers only: nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import ROOT, machine, zswarm_cmd

SCENARIO = ROOT / "scenarios" / "paper-fig3.toml"
AVX512 = "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR X86_V4"
VARIANTS: dict[str, dict[str, str]] = {
    "default": {},
    "threads1": {"OPENBLAS_NUM_THREADS": "1"},
    "haswell": {"OPENBLAS_CORETYPE": "Haswell"},
    "skylakex": {"OPENBLAS_CORETYPE": "SkylakeX"},
    "zen": {"OPENBLAS_CORETYPE": "Zen"},
    "sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "avx2": {"NPY_DISABLE_CPU_FEATURES": AVX512},
}


def run_one(name: str, out: Path) -> dict[str, Any]:
    env = {**os.environ, **VARIANTS[name], "CI": "1"}
    t0 = time.perf_counter()
    r = subprocess.run(
        [
            *zswarm_cmd(),
            "simulate",
            str(SCENARIO),
            "--out",
            str(out),
            "--integrator",
            "radau",
            "--sign-layer",
            "0.2",
            "--no-figure",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    wall = time.perf_counter() - t0
    row: dict[str, Any] = {
        "variant": name,
        "env": VARIANTS[name],
        "exit": r.returncode,
        "wall_s": round(wall, 1),
    }
    if not (out / "report.json").exists():
        row["error"] = (r.stderr or r.stdout).strip().splitlines()[-1:]
        return row
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    with np.load(out / "trajectory.npz") as z:
        q = z["q"][-1]
    i, j = np.triu_indices(len(q), 1)
    row.update(
        passed=report["passed"],
        at_rest_from=report["at_rest_from"],
        min_distance=report["min_distance"],
        pairs=np.linalg.norm(q[i] - q[j], axis=1).tolist(),
    )
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; known: {', '.join(VARIANTS)}")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for name in names:
                row = run_one(name, Path(tmp) / f"{name}-{k}")
                row["round"] = k
                rows.append(row)
                print(json.dumps({x: y for x, y in row.items() if x != "pairs"}), flush=True)
    ref = next((r["pairs"] for r in rows if "pairs" in r), None)
    print(
        f"\n{'variant':12} {'round':>5} {'wall s':>7} {'rest at s':>10} {'verdict':>8} "
        f"{'closest m':>11} {'shape Δ m':>10}"
    )
    for r in rows:
        if "pairs" not in r:
            print(f"{r['variant']:12} {r['round']:5d} {r['wall_s']:7.1f} error {r['error']}")
            continue
        delta = float(np.abs(np.array(r["pairs"]) - np.array(ref)).max())
        r["shape_delta_m"] = delta
        rest = r["at_rest_from"]
        print(
            f"{r['variant']:12} {r['round']:5d} {r['wall_s']:7.1f} "
            f"{rest if rest is not None else float('nan'):10.3f} "
            f"{'PASSED' if r['passed'] else 'FAILED':>8} {r['min_distance']:11.7f} "
            f"{delta:10.2e}"
        )
    if args.json:
        args.json.write_text(
            json.dumps({"machine": machine(), "rows": rows}, indent=1), encoding="utf-8"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
