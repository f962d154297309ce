"""Closed-loop episodes of a controller in an arm world, summarised (the numbers and figures
of docs/control.md).

    python scripts/control_report.py --controller envnet --runs runs/envnet [runs/vunet] \
        --world arm/0 --episodes 10 --out out/control_report [--video-of 0]

Each episode starts 15-25 cm and up to 0.3 rad from the goal view at ``READY`` (seeds
0..episodes-1, the same starts for every controller) and runs 30 steps at 2 Hz. Writes
``summary.json`` (per episode and overall: final and best errors, success at 5 cm), the episode
folder of ``--video-of`` (JSON, CSV, MP4, Rerun), and ``strip.png``: start view, goal, final view
and the error curves of every episode.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
from exdof.cli.common import parse_runs, parse_settings
from exdof.control import ControllerConfig, SimArm, make_controller
from exdof.control.episode import EPISODE_STEPS, run_episode, sample_start, write_episode
from exdof.eval.metrics import final_success, trial_success
from exdof.eval.protocols import TRIALS
from exdof.geometry import kinematics
from exdof.provenance import provenance
from exdof.sim import make_world
from exdof.viz import episode_strip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", default="envnet")
    ap.add_argument("--runs", nargs="+", required=True)
    ap.add_argument("--world", default="arm/0")
    ap.add_argument("--episodes", type=int, default=TRIALS)
    ap.add_argument("--steps", type=int, default=EPISODE_STEPS)
    ap.add_argument("--video-of", type=int, default=0, help="which episode to record in full")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--mask-robot", action="store_true")
    ap.add_argument("--gain", type=float, nargs=2, default=ControllerConfig.gain, metavar=("T", "R"))
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="other controller settings")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    runs = parse_runs(args.runs)
    settings = {"mask_robot": args.mask_robot, "gain": tuple(args.gain), **parse_settings(args.set)}
    ctrl = make_controller(args.controller, runs=runs, **settings)
    robot = SimArm(make_world(args.world), camera=ctrl.camera)
    goal = np.array(kinematics.READY)
    args.out.mkdir(parents=True, exist_ok=True)
    episodes, rows = [], []
    for seed in range(args.episodes):
        start = sample_start(robot, goal, seed=seed)
        ep = run_episode(robot, ctrl, goal, start, steps=args.steps, predict=seed == args.video_of)
        episodes.append(ep)
        s = ep.summary
        rows.append({"seed": seed, **s, "success": final_success(s)})
        print(
            f"seed {seed}: {100 * s['start_e_p']:.1f} cm -> final {100 * s['final_e_p']:.1f} cm / "
            f"{s['final_e_r']:.3f} rad (best {100 * s['best_e_p']:.1f} cm), {s['steps']} steps"
            + (", stuck" if s["stuck"] else "")
        )
        sys.stdout.flush()
        if seed == args.video_of:
            write_episode(ep, args.out / f"episode_{seed}", meta={"world": args.world, "seed": seed})
    final = np.array([r["final_e_p"] for r in rows])
    overall = {
        "controller": args.controller,
        "mask_robot": bool(settings["mask_robot"]),
        "gain": list(settings["gain"]),
        "settings": {k: v for k, v in settings.items() if k not in ("mask_robot", "gain")},
        "world": args.world,
        "episodes": args.episodes,
        "success_rate_final_5cm": float(np.mean([final_success(r) for r in rows])),
        "success_rate_best_5cm": float(np.mean([trial_success(r) for r in rows])),
        "final_e_p_median": float(np.median(final)),
        "start_e_p_median": float(np.median([r["start_e_p"] for r in rows])),
        "stuck": int(sum(r["stuck"] for r in rows)),
        "act_ms_median": float(np.median([r["act_ms_median"] for r in rows])),
    }
    doc = {"overall": overall, "episodes": rows, "runs": {k: str(v) for k, v in runs.items()}, **provenance()}
    (args.out / "summary.json").write_text(json.dumps(doc, indent=1))
    first = args.video_of if 0 <= args.video_of < len(episodes) else 0
    order = [first] + [i for i in range(len(episodes)) if i != first]
    episode_strip(
        [episodes[i] for i in order],
        args.out / "strip.png",
        f"{args.controller} in {args.world}: {100 * overall['success_rate_final_5cm']:.0f}% end within 5 cm "
        f"({args.episodes} episodes)",
    )
    print(json.dumps(overall, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
