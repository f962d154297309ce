"""Validation curves of two training recipes on the same data: are they the same within
run-to-run noise?

    python benchmarks/train_curves.py --before RUN RUN --after RUN RUN [--metric J_v] [--figure PNG]

Each RUN is a training run folder (its ``metrics.csv``); the runs of a side differ only in their
seed. Printed per validation step: each side's mean over its seeds, the difference of the means
(after - before), and the run-to-run noise: the largest difference between two seeds of the
same side at that step. The recipes agree where the difference of the means stays within that
noise. ``--figure`` draws both sides' curves (each seed thin, the mean thick).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path


def curve(run: Path, metric: str) -> dict[int, float]:
    """``{step: value}`` of the validation ``metric`` in ``run/metrics.csv``."""
    with (run / "metrics.csv").open() as f:
        return {
            int(r["step"]): float(r["value"])
            for r in csv.DictReader(f)
            if r["split"] == "val" and r["metric"] == metric
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", nargs="+", type=Path, required=True, help="runs of the first recipe (one per seed)")
    ap.add_argument("--after", nargs="+", type=Path, required=True, help="runs of the second recipe (one per seed)")
    ap.add_argument("--metric", default="J_v", help="validation metric (default J_v, the plain masked L1)")
    ap.add_argument("--labels", nargs=2, default=["before", "after"])
    ap.add_argument("--figure", type=Path, help="write the curves to this PNG")
    args = ap.parse_args(argv)
    sides = {
        args.labels[0]: [curve(r, args.metric) for r in args.before],
        args.labels[1]: [curve(r, args.metric) for r in args.after],
    }
    steps = sorted(set.intersection(*(set(c) for cs in sides.values() for c in cs)))
    if not steps:
        print("no validation step common to every run", file=sys.stderr)
        return 2
    a, b = args.labels
    print(f"| step | {a} (mean) | {b} (mean) | {b} - {a} | run-to-run noise (largest seed gap) | within noise |")
    print("|---:|---:|---:|---:|---:|:---:|")
    inside = 0
    for s in steps:
        ma = statistics.mean(c[s] for c in sides[a])
        mb = statistics.mean(c[s] for c in sides[b])
        noise = max(max(c[s] for c in cs) - min(c[s] for c in cs) for cs in sides.values())
        ok = abs(mb - ma) <= noise
        inside += ok
        print(f"| {s} | {ma:.5f} | {mb:.5f} | {mb - ma:+.5f} | {noise:.5f} | {'yes' if ok else 'no'} |")
    print(f"\n{inside}/{len(steps)} validation steps within run-to-run noise")
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
        for (label, cs), color in zip(sides.items(), ("tab:blue", "tab:orange"), strict=True):
            for c in cs:
                ax.plot(steps, [c[s] for s in steps], color=color, lw=0.8, alpha=0.5)
            ax.plot(
                steps,
                [statistics.mean(c[s] for c in cs) for s in steps],
                color=color,
                lw=2.2,
                label=f"{label} (mean of {len(cs)} seeds)",
            )
        ax.set_xlabel("optimizer step")
        ax.set_ylabel(f"validation {args.metric}")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.figure)
        print(f"figure: {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
