"""What EnvNet and ObjNet read in object-reaching trials, open loop (docs/ablation.md, "What
ObjNet reads"): for each trial the goal view is taken at the grasp pose with the object at its
origin, the object is displaced, and the two policies read the view from two places:

- ``handover``: the grasp pose itself, where the scene matches the goal and only the object has
  moved (as where the selector hands over to ObjNet): the truth is the object's displacement,
  seen in the camera frame; EnvNet, which follows the scene, should read about nothing;
- ``start``: the trial's start pose, the truth its target (the grasp pose moved with the object);
- ``along F`` (``--along F ...``): the grasp pose moved the fraction F of the way to the target
  (translation only; the arm's joints by IK), the truth the rest of the way. Where a policy's
  reading of what is left falls to about nothing before F = 1, the closed loop stops there.

    python scripts/object_reading.py --envnet RUN --objnet RUN [--vunet RUN] [--ensemble 3] \\
        [--worlds arm/0 arm/1 arm/2] [--trials 20] [--along 0.33 0.67] [--gs-val DATA] [--out DIR]

Prints per place and reading (each policy's a(1) and a(N); with ``--vunet`` also ObjNet's
a(1) refined through the VUNet over the whole view and over its RoI, as
``ControllerConfig.objnet_roi``) the per-axis (camera body frame) correlation and slope of the
translation with the truth, the median cosine between the two, their median lengths, and how
often the paper's selector would hand over to ObjNet; ``--out`` writes ``object_reading.json``
and every reading's translations (``readings.npz``, ``PLACE/READING`` -> ``(n, 3)`` m).
``--gs-val DATA`` also reads wheeled goal pairs with ObjNet, as they are and with every goal's
scene swapped for the current view outside the RoI (``--roi-swap``'s pairs at P = 1);
``--carry DATA`` reads pairs of a carried object (``exdof sim collect --carry``) against the
object's motion. ``--changed TAU`` (with ``--vunet``) also refines ObjNet's a(1) over the RoI's
pixels that differ from the goal (``ControllerConfig.objnet_changed``). ``--costs`` (with
``--vunet``) asks what ObjNet is trained through: at the handover, the controllers' cost J_i
through the VUNet over the whole view, over ObjNet's RoI and over its changed pixels, for not
moving and for the true way to the object (and that way's opposite), and how often the true way
costs less than not moving.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from exdof.control import SimArm, make_controller, select
from exdof.control.controllers import REFINE_ITERS
from exdof.control.planner import MotionPlanner
from exdof.data.samples import DEFAULT_ROI, SampleConfig, Windows, goal_pairs, roi_mask, swap_scene
from exdof.eval.protocols import ObjectReaching, shared_world
from exdof.geometry import pose_to_action
from exdof.models import load
from exdof.train.configs import run_config
from exdof.train.validation import fixed_batches

PLACES = ("handover", "start")
AXES = ("x", "y", "z")
READINGS = ("envnet a(1)", "envnet a(N)", "objnet a(1)", "objnet a(N)")
#: ObjNet's first action refined through the VUNet over the whole view, and over its RoI.
REFINED = ("objnet a(1) refined", "objnet a(1) refined on RoI")


def _summary(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Per-axis corr and slope of ``pred`` ``(n, 3)`` on ``truth`` ``(n, 3)``, the median cosine
    and the median lengths (cm)."""
    out: dict = {}
    for k, a in enumerate(AXES):
        p, t = pred[:, k], truth[:, k]
        ok = p.std() > 1e-9 and t.std() > 1e-9
        out[f"corr {a}"] = float(np.corrcoef(p, t)[0, 1]) if ok else 0.0
        out[f"slope {a}"] = float(np.polyfit(t, p, 1)[0]) if t.std() > 1e-9 else 0.0
    n_p, n_t = np.linalg.norm(pred, axis=1), np.linalg.norm(truth, axis=1)
    cos = (pred * truth).sum(1) / np.maximum(n_p * n_t, 1e-9)
    out.update(
        cos=float(np.median(cos)), len_pred_cm=float(100 * np.median(n_p)), len_truth_cm=float(100 * np.median(n_t))
    )
    return out


def _refined_first(ctrl, robot, x, predict, seq: np.ndarray, roi: bool | float) -> np.ndarray:
    """ObjNet's first action ``(6,)`` refined through the VUNet from ``x``, the preprocessed view
    of ``robot`` now (``predict``: its ``ctrl.predictor``), with J_i over the whole view, over
    ObjNet's RoI (``True``), or over the RoI's pixels that differ from the goal by more than
    ``roi`` (a float: ``ControllerConfig.objnet_changed``)."""
    if isinstance(roi, bool):
        mask = ctrl.roi_loss_mask(robot) if roi else None
    else:
        mask = ctrl.changed_mask(x, robot, roi)
    with torch.no_grad():
        cost = ctrl.cost_fn(x, robot, mask, predict)
        a = torch.as_tensor(seq, dtype=torch.float32, device=ctrl.device)
    return ctrl.refined(a, x, robot, cost)[0][0].double().cpu().numpy()


#: The masks of ``--costs``: J_i over the whole view, ObjNet's RoI, and the RoI's changed pixels.
COST_MASKS = ("view", "RoI", "RoI changes")


def _handover_costs(ctrl, robot, x, predict, truth: np.ndarray, tau: float) -> np.ndarray:
    """``(3, 3)``: J_i per mask of :data:`COST_MASKS` for not moving, the true way ``truth``
    (4x4, the target in the camera frame) and its opposite (translation only negated), from
    ``x``, the preprocessed view of ``robot`` now (``predict``: its ``ctrl.predictor``)."""
    a = pose_to_action(torch.as_tensor(truth)).float()
    back = a.clone()
    back[:3] = -back[:3]
    acts = torch.stack([torch.zeros(6), a, back])[:, None].to(ctrl.device)  # (3, 1, 6)
    masks = (None, ctrl.roi_loss_mask(robot), ctrl.changed_mask(x, robot, tau))
    with torch.no_grad():
        return np.stack([ctrl.cost_fn(x, robot, m, predict)(acts).cpu().numpy() for m in masks])


def _print_costs(costs: np.ndarray, far: np.ndarray) -> dict:
    """The ``--costs`` table from ``(n, 3, 3)`` costs and the ``(n,)`` far-displaced flags."""
    print("| J_i over | J(not moving) | J(the true way) | J(its opposite) | true way < not moving | the same, far |")
    print("|---|---:|---:|---:|---:|---:|")
    out = {}
    for k, name in enumerate(COST_MASKS):
        J = costs[:, k]
        win = J[:, 1] < J[:, 0]
        out[name] = {"median": np.median(J, 0).tolist(), "true_way_wins": float(win.mean())}
        print(
            f"| {name} | {np.median(J[:, 0]):.4f} | {np.median(J[:, 1]):.4f} | {np.median(J[:, 2]):.4f} | "
            f"{100 * win.mean():.0f}% | {100 * win[far].mean():.0f}% |"
        )
    return out


def _along(robot: SimArm, planner: MotionPlanner, q_goal: np.ndarray, target: np.ndarray, f: float):
    """Joints ``(6,)`` that put the camera at its grasp pose (at ``q_goal``) moved the fraction ``f``
    of the way to ``target`` (world from camera, 4x4) in translation, or ``None`` where IK finds none."""
    T = robot.camera_pose_at(np.asarray(q_goal))
    T[:3, 3] += f * (target[:3, 3] - T[:3, 3])
    goals, _ = planner.ik_goals(T, np.asarray(q_goal))
    return goals[0] if goals else None


def _row(place: str, name: str, s: dict) -> str:
    """One table row of a :func:`_summary`."""
    cells = " | ".join(f"{s[f'corr {a}']:.2f} | {s[f'slope {a}']:.2f}" for a in AXES)
    return f"| {place} | {name} | {cells} | {s['cos']:.2f} | {s['len_pred_cm']:.1f} | {s['len_truth_cm']:.1f} |"


def swapped_reading(
    run: str, data: str, pairs: int = 256, seed: int = 0, shares: tuple[float, ...] = (0.0, 1.0)
) -> dict[str, dict]:
    """``run``'s open-loop translation reading of wheeled goal pairs from ``data`` (gs+), as they
    are (share 0) and with every goal's scene swapped for the current view outside the RoI
    (:func:`~exdof.data.samples.swap_scene` at P = 1): per share, corr and slope per axis. Pairs
    of carried-object data (``exdof sim collect --carry``) are read against the object's motion,
    their virtual camera turned to the object, as in training."""
    policy = load(run, expect="policy").eval()
    roi = run_config(run).sample.roi if (Path(run) / "config.json").exists() else None
    roi = DEFAULT_ROI if roi is None else roi  # the run's own training RoI
    cfg = SampleConfig(horizon=policy.config.horizon, mode="gs+", roi=roi)
    windows = Windows(data, horizon=cfg.horizon, stride=cfg.stride)
    batches = fixed_batches(windows, cfg, windows.camera, 32, pairs, seed)
    region = roi_mask(windows.camera, roi)
    out = {}
    for share in shares:
        pred, truth = [], []
        for sample, gen in batches:
            draw = torch.Generator()
            draw.set_state(gen.get_state())  # the same pairs for both shares
            p = swap_scene(goal_pairs(sample, draw), region, share, torch.Generator().manual_seed(seed))
            ar = torch.arange(p.current.shape[0])
            with torch.no_grad():
                pred.append(policy(p.current, p.goal)[ar, p.index - 1, :3])
            truth.append(sample["actions"][ar, p.index - 1, :3])
        s = _summary(torch.cat(pred).numpy().astype(np.float64), torch.cat(truth).numpy().astype(np.float64))
        out["swapped" if share else "as is"] = s
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envnet", required=True)
    ap.add_argument("--objnet", required=True)
    ap.add_argument("--ensemble", type=int, default=3, help="EnvNet's run-time ensemble (ObjNet reads once)")
    ap.add_argument("--worlds", nargs="+", default=["arm/0", "arm/1", "arm/2"])
    ap.add_argument("--trials", type=int, default=20, help="per world")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--along", type=float, nargs="*", default=[], metavar="F", help="also read at these fractions")
    ap.add_argument("--vunet", help="also ObjNet's first action refined through this VUNet, whole view and RoI")
    ap.add_argument("--out")
    ap.add_argument(
        "--gs-val", metavar="DATA", help="also ObjNet's reading of these wheeled pairs, goals swapped or not"
    )
    ap.add_argument("--carry", metavar="DATA", help="also ObjNet's reading of these carried-object pairs (--carry)")
    ap.add_argument(
        "--changed", type=float, metavar="TAU", help="with --vunet: also refined on the RoI's changed pixels"
    )
    ap.add_argument("--costs", action="store_true", help="with --vunet: J_i of the true way at the handover")
    args = ap.parse_args(argv)
    runs = {"envnet": args.envnet, "objnet": args.objnet, "vunet": args.vunet}
    refine = {"refine_iters": REFINE_ITERS, "objnet_roi": DEFAULT_ROI} if args.vunet else {}
    ctrl = make_controller("full", runs, ensemble=args.ensemble, derotate=0, **refine)
    refined = REFINED + (("objnet a(1) refined on RoI changes",) if args.changed else ())
    readings = READINGS + (refined if args.vunet else ())
    protocol = ObjectReaching()
    places = PLACES + tuple(f"along {f:g}" for f in args.along)
    rows: dict[str, dict[str, list]] = {p: {k: [] for k in (*readings, "truth", "handover")} for p in places}
    costs = []
    for world in args.worlds:
        robot = SimArm(shared_world(world), camera=ctrl.camera)
        planner = MotionPlanner(robot)
        for trial in protocol.trials(world, args.trials, seed=args.seed):
            protocol.setup(trial, robot.world)
            robot.reset(np.asarray(trial.goal_joints))
            ctrl.reset(robot.image(), robot.self_mask())
            protocol.displace(trial, robot.world)
            along = [(f"along {f:g}", _along(robot, planner, trial.goal_joints, trial.target, f)) for f in args.along]
            for place, q in (("handover", trial.goal_joints), ("start", trial.start_joints), *along):
                if q is None:
                    continue  # out of the arm's reach
                robot.reset(np.asarray(q))
                image = robot.image()
                reads = ctrl.readings(image, robot)
                truth = np.linalg.inv(robot.camera_pose) @ trial.target
                r = rows[place]
                r["truth"].append(truth[:3, 3])
                for role in ("envnet", "objnet"):
                    r[f"{role} a(N)"].append(reads[role][-1, :3])
                    r[f"{role} a(1)"].append(reads[role][0, :3])
                if args.vunet:
                    x = ctrl.preprocess(image)
                    with torch.no_grad():
                        predict = ctrl.predictor(x)  # one inverse depth for the refinements and the costs
                    for name, roi in zip(refined, (False, True, args.changed), strict=False):
                        r[name].append(_refined_first(ctrl, robot, x, predict, reads["objnet"], roi)[:3])
                r["handover"].append(select(reads["envnet"], reads["objnet"]) == "objnet")
                if args.costs and args.vunet and place == "handover":
                    costs.append(_handover_costs(ctrl, robot, x, predict, truth, args.changed or 0.1))
            robot.world.park_object(trial.object)
    result = {}
    print("| place | reading | " + " | ".join(f"corr {a} | slope {a}" for a in AXES) + " | cos | |a| cm | |truth| cm |")
    print("|---|---|" + "---:|" * 9)
    for place in places:
        r = rows[place]
        truth = np.asarray(r["truth"])
        result[place] = {"handover_rate": float(np.mean(r["handover"])), "n": len(truth)}
        for name in readings:
            s = _summary(np.asarray(r[name]), truth)
            result[place][name] = s
            print(_row(place, name, s))
        print(f"<!-- {place}: the selector hands over to ObjNet in {100 * result[place]['handover_rate']:.0f}% -->")
    if costs:
        far = np.linalg.norm(np.asarray(rows["handover"]["truth"]), axis=1) >= 0.06
        result["handover_costs"] = _print_costs(np.asarray(costs), far)
    if args.gs_val:
        result["gs_val"] = swapped_reading(args.objnet, args.gs_val, seed=args.seed)
        for name, s in result["gs_val"].items():
            print(_row("wheeled pairs", f"objnet, {name}", s))
    if args.carry:
        result["carry"] = swapped_reading(args.objnet, args.carry, seed=args.seed, shares=(0.0,))["as is"]
        print(_row("carried-object pairs", "objnet", result["carry"]))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "object_reading.json").write_text(json.dumps({"args": vars(args), **result}, indent=1))
        raw = {f"{p}/{k}": np.asarray(v) for p, r in rows.items() for k, v in r.items() if len(v)}
        np.savez(Path(args.out) / "readings.npz", **raw)  # every reading's translation, (n, 3) m
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
