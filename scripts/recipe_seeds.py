"""Train a reproduction's recipe again with other seeds (or one lever changed) and compare them.

``python scripts/recipe_seeds.py DIR OUT --seeds 1 2 3 --stop-at 4000 [--set grad_clip=1.0]``

Each seed trains ``--model`` of ``--cell`` exactly as ``exdof reproduce``'s train stage does in
``DIR`` (its data, VUNet, schedule: :func:`exdof.reproduce.pipeline.recipe_config`) into
``OUT/seed<S>``, up to ``--stop-at`` (the full run's schedule, so rerunning without it goes on
to the end as one run would). Seeds run one after the other; each is resumable. Then the
validation correlation per axis at each validation step is printed for every seed, beside
``DIR``'s own run where it has one, and written to ``OUT/curves.csv``: whether the recipe
learns a rotation by a step, seed by seed, before anything is evaluated in closed loop.

``--check DATA`` (the target robot's own recordings, e.g. ``exdof sim collect --robot arm``)
also feeds every run goal pairs from DATA (:func:`exdof.eval.offline.open_loop`) and prints
the correlation and slope per axis on them, written to ``OUT/checks.csv``. A seed that reads the
wheeled validation well can still read the arm's views at half the slope, and reach far fewer
goals (docs/ablation.md, "EnvNet GS⁺ over seeds"): keep the seed with the steepest yaw here.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from exdof.train.validation import DOF as AXES  # the validation's corr_<axis> and open_loop's metrics keys


def _value(text: str):
    """``--set`` values: JSON where they parse (numbers, lists, true), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def curves(run: Path) -> dict[int, dict[str, float]]:
    """``{step: {axis: validation corr}}`` of a run's ``metrics.csv``."""
    out: dict[int, dict[str, float]] = {}
    with open(run / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            if row["split"] == "val" and row["metric"].startswith("corr_"):
                out.setdefault(int(row["step"]), {})[row["metric"][5:]] = float(row["value"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="an `exdof reproduce` folder with its data (and the VUNet's run)")
    ap.add_argument("out", type=Path, help="the seeds' runs go to OUT/seed<S>")
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--preset", default="cpu", help="the reproduction's preset (default cpu)")
    ap.add_argument("--model", default="envnet", help="envnet, objnet, il or vunet (default envnet)")
    ap.add_argument("--cell", default="gs+", help="gs-, gs+ or arm (default gs+)")
    ap.add_argument("--stage", default=None, help="an ObjNet stage by name")
    ap.add_argument("--stop-at", type=int, default=None, help="stop each seed after this step (default: the end)")
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="one lever changed, e.g. grad_clip=1.0")
    ap.add_argument("--device", default=None)
    ap.add_argument("--every", type=int, default=500, help="print every this many steps (default 500)")
    ap.add_argument("--figure", type=Path, default=None, help="also draw the curves, one panel per axis (.png)")
    ap.add_argument("--report-only", action="store_true", help="train nothing: print (and draw) the runs in OUT")
    ap.add_argument("--check", type=Path, default=None, metavar="DATA", help="also score each run on DATA's pairs")
    ap.add_argument("--check-max-angle", type=float, default=0.8, help="--check's pairs: |rotations| below (rad)")
    ap.add_argument("--check-max-distance", type=float, default=0.4, help="--check's pairs: translation below (m)")
    args = ap.parse_args()

    from exdof.reproduce.pipeline import recipe_config
    from exdof.train.run import train

    bad = [kv for kv in args.set if "=" not in kv]
    if bad:
        raise SystemExit(f"--set takes NAME=VALUE, got {bad}")
    overrides = {k: _value(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    runs = {}
    for seed in args.seeds:
        run = args.out / f"seed{seed}"
        if args.report_only:
            if not (run / "metrics.csv").is_file():
                raise SystemExit(f"--report-only: {run} is not a training run (no metrics.csv)")
            runs[f"seed {seed}"] = run
            continue
        cfg = recipe_config(
            args.preset, args.dir, args.model, args.cell, stage=args.stage, run=run, seed=seed, **overrides
        )
        print(f"recipe_seeds: seed {seed} -> {run}", flush=True)
        train(cfg, device=args.device, progress=True, stop_at=args.stop_at)
        runs[f"seed {seed}"] = run
    name = Path(recipe_config(args.preset, args.dir, args.model, args.cell, stage=args.stage).out).name
    if (args.dir / "runs" / name / "metrics.csv").exists():
        runs = {f"the reproduction's {name}": args.dir / "runs" / name, **runs}
    table = {label: curves(run) for label, run in runs.items()}
    rows = [
        (label, step, *(c[step].get(a, float("nan")) for a in AXES))
        for label, c in table.items()
        for step in sorted(c)
        if args.stop_at is None or step <= args.stop_at
    ]
    with open(args.out / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("run", "step", *AXES))
        w.writerows(rows)
    print("| run | step | " + " | ".join(AXES) + " |\n|---|---:|" + "---:|" * len(AXES))
    for label, step, *corr in rows:
        if step % args.every == 0:
            print(f"| {label} | {step} | " + " | ".join(f"{c:+.2f}" for c in corr) + " |")
    print(f"recipe_seeds: {args.out / 'curves.csv'}")
    if args.figure:
        print(f"recipe_seeds: {figure(table, args.figure, args.stop_at)}")
    if args.check:
        check(runs, args.check, args.out / "checks.csv", args.check_max_angle, args.check_max_distance)


def check(runs: dict[str, Path], data: Path, path: Path, max_angle: float, max_distance: float) -> None:
    """Score each run's first action on ``data``'s goal pairs (rotations below ``max_angle``
    rad, translations below ``max_distance`` m; the same pairs for every run): print corr and
    slope per axis and write them to ``path`` (``run, metric, x..yaw``)."""
    from exdof.eval.offline import open_loop

    rows = []
    for label, run in runs.items():
        res = open_loop(run, data, max_angle=max_angle, max_distance=max_distance)
        for metric in ("corr", "slope"):
            rows.append((label, metric, *(res.metrics[a][metric] for a in AXES)))
        print(f"recipe_seeds: {label}: {len(res.truth)} of {res.drawn} pairs of {data}", flush=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("run", "metric", *AXES))
        w.writerows(rows)
    print(f"\non {data.name}'s pairs (corr / slope):\n| run | " + " | ".join(AXES) + " |\n|---|" + "---:|" * len(AXES))
    for (label, _, *corr), (_, _, *slope) in zip(rows[::2], rows[1::2], strict=True):
        print(f"| {label} | " + " | ".join(f"{c:+.2f} / {s:+.2f}" for c, s in zip(corr, slope, strict=True)) + " |")
    print(f"recipe_seeds: {path}")


def figure(table: dict[str, dict[int, dict[str, float]]], path: Path, last: int | None) -> Path:
    """Validation corr against the step, one panel per axis, one line per run."""
    from exdof.viz import plt, save_figure

    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True, sharey=True)
    for ax, axis in zip(axes.flat, AXES, strict=True):
        for label, c in table.items():
            steps = [s for s in sorted(c) if last is None or s <= last]
            ax.plot(steps, [c[s].get(axis, float("nan")) for s in steps], label=label, lw=1.2)
        ax.set(title=axis, ylim=(-0.4, 1.0))
        ax.axhline(0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("step")
    for ax in axes[:, 0]:
        ax.set_ylabel("validation corr")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


if __name__ == "__main__":
    main()
