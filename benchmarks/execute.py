"""Simulated arm execution: wall time of ``SimArm.execute`` per planned move, beside the loop it
replaced and beside the physics alone, measured in the same run on the same moves.

    python benchmarks/execute.py [--world arm/0] [--moves 40] [--rounds 3] [--seed 0]

``--moves`` reachable moves of the kind a control step plans (from the ready pose, up to 5 cm
and 0.15 rad), planned once; each round then executes every move from its start three ways, in
turn:

- ``execute``: ``SimArm.execute`` as it is: the tracking phase's setpoints (the trajectory
  interpolated at every physics step, plus its velocity lead) computed at once, then the loop of
  ``mj_step``;
- ``peer: per-step setpoints``: the loop before (2026-12-25), the same setpoints interpolated
  joint by joint inside the loop at every physics step;
- ``floor: mj_step alone``: as many ``mj_step`` calls as the move took, nothing else: what no
  execution loop can beat.

The first two must end every move in the same joints, with the same tracking error and contact,
bit for bit (checked). Printed: the median milliseconds per move over moves and rounds, the
ratio to the peer, and the physics steps per move. Medians and ratios: these machines are
noisy.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from exdof.control import MotionPlanner, SimArm
from exdof.geometry import action_to_pose, kinematics
from exdof.sim import make_world


def per_step_execute(arm: SimArm, trajectory) -> tuple[np.ndarray, float, bool]:
    """The loop before (the peer): setpoints interpolated joint by joint at every physics step,
    with the same bookkeeping (tracking error, contact). Returns the final joints ``(6,)``, the
    largest tracking error (rad) and whether the arm touched anything."""
    import mujoco

    m, d = arm.world.model, arm.world.data
    dt = m.opt.timestep
    n_track = int(np.ceil(trajectory.duration / dt))
    n_settle = int(np.ceil(arm.settle_max / dt))
    goal = trajectory.q[-1]
    t_ref, v_ref = trajectory.t, trajectory.velocity()
    act, qadr, dadr, lead_gain, geoms = arm._act, arm._qadr, arm._dadr, arm._lead, arm._arm_geoms
    err, contact = 0.0, False
    for k in range(n_track + n_settle):
        s = (k + 1) * dt
        ref = trajectory.at(s) if k < n_track else goal
        if k < n_track:
            lead = np.array([np.interp(s, t_ref, v_ref[:, j]) for j in range(6)]) * lead_gain
            d.ctrl[act] = ref + lead
        else:
            d.ctrl[act] = goal
        mujoco.mj_step(m, d)
        q, qd = d.qpos[qadr], d.qvel[dadr]
        err = max(err, float(np.abs(q - ref).max()))
        contact = contact or any(d.contact[i].geom1 in geoms or d.contact[i].geom2 in geoms for i in range(d.ncon))
        if k >= n_track and np.abs(q - goal).max() < arm.settle_tol and np.abs(qd).max() < arm.settle_tol:
            break
    mujoco.mj_kinematics(m, d)
    return d.qpos[qadr].copy(), err, contact


def _moves(arm: SimArm, n: int, seed: int) -> list:
    """``n`` planned moves from the ready pose: (start joints, trajectory)."""
    rng = np.random.default_rng(seed)
    planner = MotionPlanner(arm)
    ready = np.asarray(kinematics.READY)
    out = []
    while len(out) < n:
        arm.reset(ready)
        a = np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.15, 0.15, 3)])
        target = arm.camera_pose @ action_to_pose(torch.as_tensor(a)).numpy()
        plan = planner.plan_to_pose(target)
        if plan.ok:
            out.append((ready, plan.trajectory))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="arm/0")
    ap.add_argument("--moves", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import mujoco

    arm = SimArm(make_world(args.world))
    moves = _moves(arm, args.moves, args.seed)
    times: dict[str, list[float]] = {"execute": [], "peer: per-step setpoints": [], "floor: mj_step alone": []}
    steps = []
    for _ in range(args.rounds):
        for q0, traj in moves:
            arm.reset(q0)
            t0 = time.perf_counter()
            ex = arm.execute(traj)
            t1 = time.perf_counter()
            arm.reset(q0)
            t2 = time.perf_counter()
            q_peer, err, contact = per_step_execute(arm, traj)
            t3 = time.perf_counter()
            if not np.array_equal(ex.joints, q_peer) or (ex.tracking_error, ex.contact) != (err, contact):
                print(f"FAIL: execute and the peer differ: {ex} against {q_peer}, {err}, {contact}")
                return 1
            n = round(ex.duration / arm.world.model.opt.timestep)
            arm.reset(q0)
            m, d = arm.world.model, arm.world.data
            t4 = time.perf_counter()
            for _k in range(n):
                mujoco.mj_step(m, d)
            t5 = time.perf_counter()
            times["execute"].append(t1 - t0)
            times["peer: per-step setpoints"].append(t3 - t2)
            times["floor: mj_step alone"].append(t5 - t4)
            steps.append(n)
    peer = statistics.median(times["peer: per-step setpoints"])
    print(
        f"{len(moves)} moves x {args.rounds} rounds in {args.world}; median {statistics.median(steps):.0f} physics "
        f"steps a move (timestep {arm.world.model.opt.timestep * 1000:.1f} ms)\n"
    )
    print("| loop | ms a move (median) | interquartile ms | vs the peer |")
    print("|---|---:|---:|---:|")
    for name, v in times.items():
        q = statistics.quantiles(v, n=4)
        print(
            f"| {name} | {1000 * statistics.median(v):.1f} | {1000 * q[0]:.1f}-{1000 * q[2]:.1f} | "
            f"{statistics.median(v) / peer:.2f}x |"
        )
    print("\nexecute and the peer ended every move in the same joints, tracking error and contact (bit for bit)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
