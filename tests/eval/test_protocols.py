"""The protocols' trials: in range, reproducible, independent of how many are asked for, and
(object reaching) targets that move with the object."""

from __future__ import annotations

import numpy as np
import pytest

from exdof.control import MotionPlanner
from exdof.control.episode import pose_errors
from exdof.eval.protocols import ObjectReaching, PoseReaching, Trial, _robot, make_protocol


def test_pose_reaching_trials_are_in_range_and_reproducible():
    p = PoseReaching(distance=(0.05, 0.4), max_angle=0.8, frames=300)
    trials = p.trials("arm/0", 12, seed=0)
    robot = _robot("arm/0")
    for t in trials:
        q0, q1 = np.array(t.start_joints), np.array(t.goal_joints)
        np.testing.assert_allclose(robot.camera_pose_at(q1), t.target, atol=1e-9)
        e_p, e_r = pose_errors(robot.camera_pose_at(q0), t.target)
        assert 0.05 <= e_p <= 0.4 and e_r <= 0.8
        assert robot.within_limits(q0) and not robot.in_collision(q0) and not robot.in_collision(q1)
    assert len({t.seed for t in trials}) == 12 and [t.index for t in trials] == list(range(12))
    # Trial k is trial k whatever the count or the start index; another seed, other trials.
    assert p.trials("arm/0", 5, seed=0)[3] == trials[3]
    assert p.trials("arm/0", 2, seed=0, start=7) == trials[7:9]
    assert p.trials("arm/0", 3, seed=1)[0].start_joints != trials[0].start_joints
    assert Trial.from_dict(trials[2].to_dict()) == trials[2]


def test_object_reaching_targets_move_with_the_object():
    p = ObjectReaching()
    trials = p.trials("arm/1", 20, seed=0)
    origin, G = p.frames("arm/1")
    robot = _robot("arm/1")
    planner = MotionPlanner(robot)
    np.testing.assert_allclose(robot.camera_pose_at(np.array(trials[0].goal_joints)), G, atol=1e-9)
    Tb = robot.T_world_from_base
    for t in trials:
        T = t.target
        shift = T[:3, 3] - G[:3, 3]
        np.testing.assert_allclose(T[:3, :3], G[:3, :3])  # the grasp orientation is kept
        np.testing.assert_allclose(shift[:2], t.displacement, atol=1e-12)
        assert shift[2] == pytest.approx(0.0, abs=1e-12)
        along, across = shift[:2] @ Tb[:2, 1], shift[:2] @ -Tb[:2, 0]
        assert abs(along) <= 0.175 and abs(across) <= 0.10
        assert planner.ik_goals(T, np.array(t.goal_joints))[0], "every displaced target is reachable"
        assert t.origin == pytest.approx(tuple(origin[:2]))
    assert [t.object for t in trials[:5]] == ["box", "can", "cup", "bottle", "toy"]
    starts = {t.start_joints for t in trials}
    assert len(starts) == 4  # 20 trials: every start pose, five objects each
    spread = np.array([t.displacement for t in trials])
    assert spread.std(axis=0).min() > 0.02  # not all at the origin


def test_bad_protocol_options_are_refused():
    with pytest.raises(ValueError, match="no options"):
        make_protocol("pose-reaching", range_x=0.3)
    with pytest.raises(ValueError, match="unknown protocol"):
        make_protocol("grasping")
    with pytest.raises(ValueError, match="distance"):
        PoseReaching(distance=(0.3, 0.1))
    with pytest.raises(ValueError, match="unknown objects"):
        ObjectReaching(objects=("banana",))
    # Options read back from JSON (lists) work.
    assert make_protocol("pose-reaching", distance=[0.05, 0.3]).distance == (0.05, 0.3)
