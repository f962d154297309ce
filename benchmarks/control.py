"""Control-system latency: ``act`` (policy + selector + planning, rendering excluded) per
controller, and the motion planner's success rate and time.

    python benchmarks/control.py [--runs ROLE=DIR ...] [--devices cpu cuda] [--threads 2] [--calls 20]

Networks are the ``cpu`` preset's (64 px, the widths of ``exdof.train.configs.TRAIN_PRESETS``),
random-initialised unless ``--runs`` gives trained ones (latency does not depend on the weights;
what the planner is asked does). Views are rendered beforehand in ``arm/0`` from starts 15-25 cm
from the goal, so the numbers exclude rendering. Beside the controllers, in the same run:

- ``ro (naive)``: the same CEM with the VUNet fed one copy of the image per candidate and the
  generic training loss per candidate, the peer of the optimised cost path;
- ``envnet+refine``, ``full+refine``: with the refinement through the VUNet (``refine_iters=40``,
  the shipped weights' settings; beyond the paper), beside the same controllers without it;
- the planner alone on 200 random relative targets (5-20 cm, up to 0.3 rad): success rate,
  the share solved by the straight path, and the median time.

The paper's budget is 500 ms a control step (2 Hz). Medians and 90th percentiles over ``--calls``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
from exdof.control import MotionPlanner, SimArm, make_controller
from exdof.control.controllers import ROController
from exdof.control.episode import sample_start
from exdof.geometry import DualFisheye, action_to_pose, kinematics
from exdof.models import Policy, PolicyConfig, VUNetConfig, make_vunet
from exdof.models.losses import image_loss
from exdof.sim import make_world
from exdof.train.configs import TRAIN_PRESETS


def _models(runs: dict[str, str], device: str) -> dict[str, torch.nn.Module]:
    from exdof.models import load

    p = TRAIN_PRESETS["cpu"]
    torch.manual_seed(0)
    out = {
        "vunet": make_vunet(VUNetConfig(size=p["size"], widths=p["vunet_widths"])),
        "envnet": Policy(PolicyConfig("envnet", size=p["size"], widths=p["policy_widths"])),
        "objnet": Policy(PolicyConfig("objnet", size=p["size"], widths=p["policy_widths"])),
        "il": Policy(PolicyConfig("il", size=p["size"], widths=p["policy_widths"])),
    }
    for role, run in runs.items():
        out[role] = load(run, expect="vunet" if role == "vunet" else "policy")
    return {k: m.to(device).eval().requires_grad_(False) for k, m in out.items()}


class NaiveRO(ROController):
    """The peer: per-candidate image copies and the generic loss, per candidate sequence."""

    def cost_fn(self, image, robot):
        mask = self.loss_mask(robot)

        def cost(actions):
            M = actions.shape[0]
            pred = self.vunet(image.expand(M, -1, -1, -1).contiguous(), actions.to(self.device))
            return torch.stack(
                [image_loss(pred[m : m + 1], self.goal[:, None], mask[None, None], self.scales)[0] for m in range(M)]
            )

        return cost


def _time_controller(ctrl, robot, views, goal, calls: int) -> dict[str, float]:
    ctrl.reset(goal)
    for v in views[:2]:  # warm-up
        ctrl.act(v, robot)
    rows = []
    for k in range(calls):
        d = ctrl.act(views[k % len(views)], robot)
        rows.append(d.seconds)
    total = [r["total"] * 1e3 for r in rows]
    plan = [r["plan"] * 1e3 for r in rows]
    return {
        "median_ms": statistics.median(total),
        "p90_ms": float(np.percentile(total, 90)),
        "plan_ms": statistics.median(plan),
        "plan_share": statistics.median(plan) / statistics.median(total),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="*", default=[], metavar="ROLE=DIR")
    ap.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--targets", type=int, default=200)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    runs = dict(r.split("=", 1) for r in args.runs)
    size = TRAIN_PRESETS["cpu"]["size"]
    robot = SimArm(make_world("arm/0"), camera=DualFisheye(size))
    ready = np.array(kinematics.READY)
    robot.reset(ready)
    goal = robot.image()
    views = []
    for seed in range(8):
        robot.reset(sample_start(robot, ready, seed=seed))
        views.append(robot.image())
    robot.reset(ready)
    print(f"# act latency, arm/0, {size} px, {args.threads} CPU threads, {args.calls} calls (rendering excluded)")
    head = ("controller", "device", "median ms", "p90 ms", "planner ms", "planner share")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for device in args.devices:
        if device == "cuda" and not torch.cuda.is_available():
            print(f"| {'(cuda)':<12} | {'-':<6} | {'n/a':>9} | {'':>7} | {'':>10} | {'':>13} |")
            continue
        models = _models(runs, device)
        env, full = {"envnet": models["envnet"]}, {"envnet": models["envnet"], "objnet": models["objnet"]}
        from exdof.reproduce.pipeline import REFINED_VARIANTS  # the evaluated (and shipped) refined variants' settings

        combos = {
            "envnet": ("envnet", env, {}),
            "full": ("full", full, {}),
            "il": ("il", {"il": models["il"]}, {}),
            "ro": ("ro", {"vunet": models["vunet"]}, {}),
            "envnet+refine": ("envnet", {**env, "vunet": models["vunet"]}, REFINED_VARIANTS["envnet+refine"]),
            "full+refine": ("full", {**full, "vunet": models["vunet"]}, REFINED_VARIANTS["full+refine"]),
        }
        for name, (controller, ms, settings) in combos.items():
            ctrl = make_controller(controller, models=ms, device=device, **settings)
            r = _time_controller(ctrl, robot, views, goal, args.calls)
            print(
                f"| {name:<12} | {device:<6} | {r['median_ms']:9.1f} | {r['p90_ms']:7.1f} | {r['plan_ms']:10.1f} | "
                f"{100 * r['plan_share']:12.0f}% |"
            )
            sys.stdout.flush()
        base = make_controller("ro", models={"vunet": models["vunet"]}, device=device)
        naive = NaiveRO(base.models, base.config)
        r = _time_controller(naive, robot, views, goal, max(3, args.calls // 4))
        print(
            f"| {'ro (naive)':<12} | {device:<6} | {r['median_ms']:9.1f} | {r['p90_ms']:7.1f} | {r['plan_ms']:10.1f} | "
            f"{100 * r['plan_share']:12.0f}% |"
        )
    # The planner alone.
    rng = np.random.default_rng(0)
    planner = MotionPlanner(robot)
    ok = straight = 0
    times = []
    reasons: dict[str, int] = {}
    for _ in range(args.targets):
        u = rng.normal(size=3)
        a = np.concatenate([rng.uniform(0.05, 0.2) * u / np.linalg.norm(u), rng.uniform(-0.3, 0.3, 3)])
        robot.reset(ready)
        t0 = time.perf_counter()
        plan = planner.plan(action_to_pose(torch.tensor(a)).numpy())
        times.append((time.perf_counter() - t0) * 1e3)
        ok += plan.ok
        straight += plan.method == "straight"
        if not plan.ok:
            reasons[plan.reason] = reasons.get(plan.reason, 0) + 1
    print()
    print(f"# planner, {args.targets} random relative targets from READY (5-20 cm, <= 0.3 rad per axis)")
    print("| success | straight path | median ms | p90 ms | failures |")
    print("|---|---|---|---|---|")
    print(
        f"| {100 * ok / args.targets:.1f}% | {100 * straight / max(ok, 1):.0f}% of successes | "
        f"{statistics.median(times):.1f} | {np.percentile(times, 90):.1f} | {reasons or '-'} |"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
