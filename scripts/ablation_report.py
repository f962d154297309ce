"""The ablation table and figure of docs/ablation.md from paired evaluation trials.

    python scripts/ablation_report.py EVAL_DIR [EVAL_DIR ...] --chain envnet:a0 envnet:a1 ... \\
        [--labels "as shipped" "+ mask" ...] [--figure docs/figures/ablation.png]

Every method of ``--chain`` ran the same trials (the same evaluation seed and worlds), so each
lever's effect is the paired difference to the method before it (``--vs-first``: to the first,
e.g. seeds of a recipe against its shipped run; an entry not run in a family says so)
(:func:`exdof.eval.report.paired_difference`: the 95% bootstrap interval over the matched
trials). Prints a Markdown table per family (Sim, Held-out) with SR, stuck rate and the
failure reasons (:func:`exdof.eval.report.failure_summary`), and draws SR and stuck rate with
their intervals.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from exdof.eval.report import bootstrap_ci, failure_summary, load_trials_of, paired_difference


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--chain", nargs="+", required=True, metavar="METHOD:DATA")
    ap.add_argument("--labels", nargs="+", help="a label per chain entry")
    ap.add_argument("--figure", type=Path)
    ap.add_argument("--vs-first", action="store_true", help="pair every entry with the first (seeds of a recipe)")
    args = ap.parse_args(argv)
    cols = load_trials_of(args.dirs)
    chain = [tuple(m.partition(":")[::2]) for m in args.chain]
    labels = args.labels or args.chain
    if len(labels) != len(chain):
        raise SystemExit("give one label per chain entry")
    families = [f for f in ("sim", "heldout") if f in set(cols["family"].tolist())]
    rates = {}
    for family in families:
        print(f"\n{family}\n")
        vs = "the first" if args.vs_first else "previous"
        print(f"| step | n | SR % [95% CI] | vs {vs}, paired [95% CI] | stuck % | vs {vs} | "
              "unreachable / collision / other % of failed attempts | ran a(2..N) % |")  # fmt: skip
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for k, (m, label) in enumerate(zip(chain, labels, strict=True)):
            sel = (cols["method"] == m[0]) & (cols["data"] == m[1]) & (cols["family"] == family)
            idx = np.flatnonzero(sel)
            if len(idx) == 0:  # e.g. a lever run on the Sim worlds only
                rates[(family, k)] = (np.nan,) * 4
                print(f"| {label} | 0 | not run | | | | | |")
                continue
            s = cols["success"][idx].astype(bool)
            lo, hi = bootstrap_ci(s)
            f = failure_summary(cols, idx)
            rates[(family, k)] = (s.mean(), lo, hi, f["stuck"])
            ref = 0 if args.vs_first else k - 1
            if k and not np.isnan(rates[(family, ref)][0]):
                d = paired_difference(cols, chain[ref], m, "success", family=family)
                t = paired_difference(cols, chain[ref], m, "stuck", family=family)
                diff = f"{100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"
                tdiff = f"{100 * t['diff']:+.1f} [{100 * t['lo']:+.1f}, {100 * t['hi']:+.1f}]"
            else:
                diff = tdiff = "-"
            shares = (f["unreachable"], f["collision"], f["limits"] + f["other"])
            reasons = " / ".join(f"{100 * v:.0f}" for v in shares)
            print(
                f"| {label} | {len(idx)} | {100 * s.mean():.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {diff} | "
                f"{100 * f['stuck']:.1f} | {tdiff} | {reasons} | {100 * f['step_later']:.0f} |"
            )
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        x = np.arange(len(chain))
        for ax, what in zip(axes, ("SR", "stuck"), strict=True):
            for j, family in enumerate(families):
                v = np.array([rates[(family, k)] for k in range(len(chain))])
                off = (j - 0.5 * (len(families) - 1)) * 0.3
                if what == "SR":
                    ax.bar(x + off, 100 * v[:, 0], 0.3, label=family,
                           yerr=[100 * (v[:, 0] - v[:, 1]), 100 * (v[:, 2] - v[:, 0])], capsize=3)  # fmt: skip
                else:
                    ax.bar(x + off, 100 * v[:, 3], 0.3, label=family)
            ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
            ax.set_title("success rate % (95% CI)" if what == "SR" else "stuck %")
            ax.grid(axis="y", alpha=0.3)
        axes[0].legend()
        fig.tight_layout()
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.figure, dpi=120)
        print(f"\nfigure: {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
