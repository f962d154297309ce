"""The train stage's runs side by side: two runs at once, a thread each, against one run with
every thread, on the reproduction's own data and recipe; and the train stage's wall time that
the schedule gives from it.

    python benchmarks/train_parallel.py DIR [--pairs envnet:gs+,il:gs+ vunet:gs+,envnet:gs+]
                                            [--steps 200] [--rounds 2] [--precision auto]
                                            [--minutes-of DIR2]

DIR is an ``exdof reproduce`` folder with its data and VUNets (``--stage data``, and the VUNets
the policies train through). For each pair of runs (``model:cell``, the recipe's configs,
:func:`exdof.reproduce.pipeline.recipe_config`, in scratch folders), in alternating rounds:

- *alone*: each run by itself with all the cores' threads (the train stage one after the other);
- *side by side*: both at once, each with ``cores / 2`` threads (``exdof reproduce --parallel 2``).

Each run trains ``--steps`` steps of its real loop (loader worker processes, validation left
out: ``val_every`` past the end); its speed is the median of its logged samples/s after step 50.
The table gives each run's speed both ways and the pair's *work rate* side by side: the sum of
each run's speed beside the other over its speed alone (2.0: the cores are used twice as well;
1.0: nothing is gained).

Then the train stage's wall time: every run of ``--minutes-of`` (a finished reproduction: each
run's quiet minutes, :func:`exdof.reproduce.summary.train_log`) scheduled as
:func:`exdof.reproduce.schedule.run_graph` would start them (the same order, dependencies and
thread rule), a run taking its minutes alone when it has the cores to itself and its minutes
over the measured ratio (beside / alone) of its kind beside the other's when it shares them
(ObjNet as EnvNet; a pair not measured at the median ratio). Without a DIR to measure in,
``--paces`` gives the ratios (``kind:other=ratio``, e.g. ``envnet:il=0.57``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WARMUP = 50  # logged steps before a run's speed is read


def _worker(config: str, threads: int, steps: int) -> None:
    import torch

    from exdof.train.configs import TrainConfig
    from exdof.train.run import train

    torch.set_num_threads(threads)
    train(TrainConfig.from_dict(json.loads(config)), progress=False, stop_at=steps)


def _config(dir_: Path, spec: str, run: Path, precision: str, steps: int) -> str:
    from exdof.reproduce.pipeline import recipe_config

    model, cell = spec.split(":")
    cfg = recipe_config("cpu", dir_, model, cell, run=run, precision=precision, val_every=10 * steps)
    return json.dumps(cfg.to_dict())


def _speed(run: Path) -> float:
    with open(run / "metrics.csv", newline="") as f:
        rates = [
            float(r["value"]) for r in csv.DictReader(f) if r["metric"] == "samples_per_s" and int(r["step"]) > WARMUP
        ]
    return statistics.median(rates)


def _train(configs: list[str], threads: int, steps: int, scratch: Path) -> list[float]:
    """Start every config at once (a process each, ``threads`` threads); their speeds."""
    runs = [Path(json.loads(c)["out"]) for c in configs]
    for r in runs:
        shutil.rmtree(r, ignore_errors=True)
    errs = [scratch / f"{r.name}.err" for r in runs]
    procs = []
    for c, err in zip(configs, errs, strict=True):
        with open(err, "w") as f:  # the child holds its own copy of the descriptor
            procs.append(
                subprocess.Popen(
                    [sys.executable, __file__, "--worker", c, str(threads), str(steps)],
                    stdout=subprocess.DEVNULL,
                    stderr=f,
                )
            )
    for p, r, err in zip(procs, runs, errs, strict=True):
        if p.wait() != 0:
            sys.exit(f"{r.name} failed: {err.read_text()[-2000:]}")
    return [_speed(r) for r in runs]


def measure(dir_: Path, pairs: list[tuple[str, str]], steps: int, rounds: int, precision: str) -> list[dict]:
    from exdof.reproduce.schedule import usable_cores

    cores = usable_cores()
    rows = []
    with tempfile.TemporaryDirectory(prefix="exdof-par-") as tmp:
        scratch = Path(tmp)
        for a, b in pairs:
            cfg = {
                s: _config(dir_, s, scratch / s.replace(":", "_").replace("+", "p"), precision, steps) for s in (a, b)
            }
            alone = {a: [], b: []}
            beside = {a: [], b: []}
            for k in range(rounds):
                print(f"  {a} | {b}: round {k + 1}/{rounds}", file=sys.stderr, flush=True)
                for s in (a, b):
                    alone[s] += _train([cfg[s]], cores, steps, scratch)
                for s, v in zip((a, b), _train([cfg[a], cfg[b]], max(1, cores // 2), steps, scratch), strict=True):
                    beside[s].append(v)
            row = {"pair": f"{a} + {b}"}
            for s in (a, b):
                row[s] = (statistics.median(alone[s]), statistics.median(beside[s]))
            row["rate"] = sum(row[s][1] / row[s][0] for s in (a, b))
            rows.append(row)
            _print_row(row)
    return rows


def _print_row(row: dict) -> None:
    """The table's lines of one pair, as soon as it is measured (a later failure keeps them)."""
    a, b = row["pair"].split(" + ")
    for s in (a, b):
        alone, beside = row[s]
        print(f"| {row['pair']} | {s} | {alone:.1f} | {beside:.1f} | {beside / alone:.2f} |", flush=True)
    print(f"| {row['pair']} | **work rate** | 1.00 | | **{row['rate']:.2f}** |", flush=True)


def kind(run: str) -> str:
    """A run's kind for the pace table: its model, ObjNet's stages and ObjNet as EnvNet (the
    same network and loss)."""
    model = run.split("_")[0]
    return "envnet" if model == "objnet" else model


def pace_table(rows: list[dict]) -> dict[tuple[str, str], float]:
    """``{(kind, kind beside it): beside / alone}`` of the measured pairs (medians over cells)."""
    got: dict[tuple[str, str], list[float]] = {}
    for row in rows:
        a, b = row["pair"].split(" + ")
        for s, o in ((a, b), (b, a)):
            got.setdefault((s.split(":")[0], o.split(":")[0]), []).append(row[s][1] / row[s][0])
    return {k: statistics.median(v) for k, v in got.items()}


def simulate(
    minutes: dict[str, float],
    after: dict[str, tuple[str, ...]],
    paces: dict[tuple[str, str], float],
    slots: int = 2,
    cores: int = 2,
) -> float:
    """The train stage's minutes with ``run_graph``'s order and thread rule (the runs in
    ``minutes``' order, their dependencies in ``after``; two slots): a run beside another goes
    at ``paces[kind, other kind]`` of its speed alone (a pair not measured: the median of those
    measured), one started alone has every core; one left alone keeps its share of the threads
    and its last pace (a bound: it goes faster with the cores to itself)."""
    from exdof.reproduce.schedule import Job, runnable, threads_for

    if slots != 2:
        raise SystemExit("simulate: the paces are measured for two runs at once")
    default = statistics.median(paces.values())
    jobs = [Job(n, after.get(n, ())) for n in minutes]
    done: set[str] = set()
    left: dict[str, float] = {}  # running: minutes of work (at the alone pace) left
    pace: dict[str, float] = {}
    t = 0.0
    while len(done) < len(jobs):
        for job in runnable(jobs, done, set(left))[: slots - len(left)]:
            alone = threads_for(job, jobs, done, set(left), cores, slots) == cores
            left[job.name], pace[job.name] = minutes[job.name], 1.0 if alone else default
        if len(left) == 2:
            a, b = left
            pace[a] = paces.get((kind(a), kind(b)), default)
            pace[b] = paces.get((kind(b), kind(a)), default)
        name = min(left, key=lambda n: left[n] / pace[n])
        dt = left[name] / pace[name]
        t += dt
        for n in left:
            left[n] -= dt * pace[n]
        del left[name]
        done.add(name)
    return t


def _stage_estimate(of: Path, paces: dict[tuple[str, str], float]) -> tuple[float, float]:
    """The train stage's quiet minutes of the reproduction ``of``: one run after the other, and
    two at once (:func:`simulate`)."""
    from exdof.reproduce.pipeline import CELLS, REPRODUCE_PRESETS, planned_runs, recipe_config, run_inputs
    from exdof.reproduce.summary import train_log

    minutes, after = {}, {}
    preset = json.loads((of / "reproduce.json").read_text())["preset"]
    for model, cell, stage in planned_runs(REPRODUCE_PRESETS[preset], tuple(c for c, _, _ in CELLS)):
        cfg = recipe_config(preset, of, model, cell, stage=stage and stage.name)
        name = Path(cfg.out).name
        minutes[name] = train_log(of / "runs" / name)["quiet_minutes"]
        after[name] = tuple(Path(d).name for d in run_inputs(cfg))
    return sum(minutes.values()), simulate(minutes, after, paces)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, nargs="?", help="an exdof reproduce folder with its data and VUNets")
    ap.add_argument(
        "--pairs", nargs="+", default=["envnet:gs+,il:gs+", "vunet:gs+,envnet:gs+", "envnet:gs+,envnet:gs-"]
    )
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    ap.add_argument("--minutes-of", type=Path, help="a finished reproduction whose runs' quiet minutes are scheduled")
    ap.add_argument("--paces", nargs="+", metavar="KIND:OTHER=RATIO", help="measured ratios instead of DIR's pairs")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.worker[0], int(args.worker[1]), int(args.worker[2]))
        return
    import torch

    t0 = time.time()
    if args.paces:
        paces = {}
        for item in args.paces:
            pair, _, value = item.partition("=")
            a, _, b = pair.partition(":")
            paces[a, b] = float(value)
    else:
        if args.dir is None:
            ap.error("give DIR (a reproduction to measure in) or --paces")
        print(
            f"torch {torch.__version__}, {os.cpu_count()} cores, precision {args.precision}, {args.steps} steps a "
            f"run, {args.rounds} alternating rounds (median samples/s after step {WARMUP})"
        )
        print(
            "\n| pair | run | alone, all threads | side by side | beside / alone |\n|---|---|---:|---:|---:|",
            flush=True,
        )
        rows = measure(args.dir, [tuple(p.split(",")) for p in args.pairs], args.steps, args.rounds, args.precision)
        paces = pace_table(rows)
    said = ", ".join(f"{a} beside {b} {v:.2f}" for (a, b), v in paces.items())
    print(f"\nbeside / alone: {said} ({time.time() - t0:.0f} s)")
    if args.minutes_of:
        one, two = _stage_estimate(args.minutes_of, paces)
        print(
            f"train stage of {args.minutes_of} (quiet minutes): one after the other {one:.0f}, "
            f"two at once {two:.0f} ({one / two:.2f}x)"
        )


if __name__ == "__main__":
    main()
