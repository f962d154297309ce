"""Evaluation throughput: pose-reaching trials per hour for MPC (EnvNet) and RO (CEM through
VUNet) on this machine, with the runner's backends side by side.

    python benchmarks/eval.py --runs vunet=RUN envnet=RUN [--trials 8] [--workers 2] [--out DIR]

Each method runs the same ``--trials`` pose-reaching trials in ``arm/0`` (30 steps at 2 Hz, no
recordings) three times in this run:

- ``serial``: the peer, all trials in this process with ``--workers`` torch threads;
- ``serial``, one thread: what one trial costs a worker process that has one core;
- ``parallel``: ``--workers`` local worker processes, one torch thread each;
- ``default``: the runner's own choice (``threads`` and ``workers`` left unset, as
  ``exdof eval`` runs without ``--threads``/``--workers``: see
  :func:`exdof.eval.runner.method_threads`), which must make at least the trials per hour of
  the best of the other three.

Printed per (method, backend): trials, end-to-end wall time (process start-up, model loading
and trial planning included), trials per hour end to end and in the steady state (processes x
3600 / the mean trial time: what a long evaluation approaches), the median wall time of a
trial, and the rows' agreement (the parallel run must give the rows of the serial run with the
same thread count exactly). Ray is not timed here (it adds its own start-up; the rows are the
same, see tests/eval/test_runner.py). Medians and ratios; the machine is noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
from exdof.cli.common import parse_runs
from exdof.control.controllers import NEEDS
from exdof.eval.methods import MethodSpec
from exdof.eval.runner import EvalConfig, read_rows, run_evaluation


def _rows(out: Path) -> list[dict]:
    keep = lambda r: {k: v for k, v in r.items() if k not in ("time", "recording", "dx", "dy")}  # noqa: E731
    return sorted((keep(r) for r in read_rows(out)), key=lambda r: (r["method"], r["key"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, metavar="[ROLE=]DIR", help="the vunet and envnet runs")
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--methods", nargs="+", default=["envnet", "ro"])
    ap.add_argument("--world", default="arm/0")
    ap.add_argument("--out", type=Path, help="keep the evaluation folders here (default: a temporary folder)")
    args = ap.parse_args(argv)
    runs = {role: str(path) for role, path in parse_runs(args.runs).items()}
    root = args.out or Path(tempfile.mkdtemp(prefix="exdof_bench_eval_"))
    table = []
    try:
        for name in args.methods:
            roles = NEEDS.get(name, ())
            spec = MethodSpec(name, "", {r: runs[r] for r in roles})
            results = {}
            backends = (
                ("serial", 0, args.workers),
                ("serial-1", 0, 1),
                ("parallel", args.workers, 1),
                ("default", None, None),
            )
            for backend, workers, threads in backends:
                cfg = EvalConfig(
                    protocol={"name": "pose-reaching"},
                    methods=[spec],
                    worlds=[args.world],
                    trials=args.trials,
                    threads=threads,
                )
                out = root / f"{name}_{backend}"
                shutil.rmtree(out, ignore_errors=True)
                t0 = time.perf_counter()
                run_evaluation(cfg, out, workers=workers, progress=False)
                wall = time.perf_counter() - t0
                rows = read_rows(out)
                results[backend] = out
                if backend == "default":  # what the runner chose
                    threads = json.loads((out / "config.json").read_text())["threads_by_method"][spec.label]
                    workers = max(1, (os.cpu_count() or 1) // threads)
                    workers = 0 if workers == 1 else workers
                row = {
                    "method": name,
                    "backend": f"{backend.split('-')[0]} ({workers or 1} proc x {threads} thr)",
                    "trials": len(rows),
                    "wall_s": wall,
                    "per_hour": 3600.0 * len(rows) / wall,
                    # Steady state: every process busy with trials (start-up and planning left out).
                    "steady": 3600.0 * max(1, workers) / statistics.mean(r["time"] for r in rows),
                    "trial_s": statistics.median(r["time"] for r in rows),
                    "sr": sum(r["success"] for r in rows) / len(rows),
                    "peer": backend == "serial",
                }
                if backend == "default":  # the rows of the serial run with its thread count, exactly
                    same = results["serial"] if threads == args.workers else results["serial-1"]
                    row["agree"] = "identical" if _rows(out) == _rows(same) else "DIFFERENT"
                elif backend == "parallel":  # same thread count as serial-1: the same rows exactly
                    row["agree"] = "identical" if _rows(out) == _rows(results["serial-1"]) else "DIFFERENT"
                elif backend == "serial-1":  # other thread count: outcomes (float reductions differ)
                    pairs = zip(_rows(results["serial"]), _rows(out), strict=True)
                    same = [a["success"] == b["success"] and abs(a["e_p"] - b["e_p"]) < 1e-3 for a, b in pairs]
                    row["agree"] = f"{sum(same)}/{len(same)} outcomes as serial"
                table.append(row)
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)
    print(f"\npose-reaching throughput in {args.world}, {args.trials} trials per method, 30 steps at 2 Hz\n")
    cols = "trials | wall s | trials/hour (end to end) | trials/hour (steady) | median s/trial | SR | rows"
    print(f"| method | backend | {cols} |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in table:
        agree = "(peer)" if r["peer"] else r["agree"]
        print(
            f"| {r['method']} | {r['backend']} | {r['trials']} | {r['wall_s']:.0f} | {r['per_hour']:.0f} | "
            f"{r['steady']:.0f} | {r['trial_s']:.1f} | {100 * r['sr']:.0f}% | {agree} |"
        )
    serial = {r["method"]: r["per_hour"] for r in table if r["peer"]}
    for r in table:
        if r["backend"].startswith("parallel"):
            print(f"\n{r['method']}: parallel / serial throughput = {r['per_hour'] / serial[r['method']]:.2f}x")
    for name in args.methods:
        rows = [r for r in table if r["method"] == name]
        best = max((r for r in rows if not r["backend"].startswith("default")), key=lambda r: r["steady"])
        default = next(r for r in rows if r["backend"].startswith("default"))
        verdict = "PASS" if default["steady"] >= 0.95 * best["steady"] else "FAIL"
        print(
            f"{verdict}: {name}: the runner's default ({default['backend']}) makes {default['steady']:.0f} trials/hour "
            f"steady, the best other setting ({best['backend']}) {best['steady']:.0f} (noise allowance 5%)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
