"""Robot body masks from segmentation rendering, the wheeled robot's body, and the objects."""

from __future__ import annotations

import numpy as np
import pytest

from exdof import DualFisheye
from exdof.sim import make_world
from exdof.sim.objects import OBJECTS


@pytest.fixture(scope="module")
def arm0():
    return make_world("arm/0")


def test_robot_mask_is_where_the_robot_changes_the_image(arm0):
    """Independent check: the pixels that change when the wheeled robot's body is taken away
    are (nearly all) inside its mask, and the mask covers the bottom of the images."""
    cam = DualFisheye(64)
    T = arm0.set_wheeled_pose(2.0, 2.5, 0.5)
    with_body = arm0.render(T, cam)
    mask = arm0.robot_mask(T, cam)
    arm0._set_mocap("wheeled_base", (0.0, 0.0, -20.0), 0.0)  # park the body, keep the camera pose
    without = arm0.render(T, cam)
    changed = np.abs(with_body.astype(int) - without.astype(int)).max(-1) > 8
    assert mask.sum() > 50
    assert (changed & ~mask).sum() <= 0.1 * changed.sum()  # bilinear colour spreads a pixel past the mask
    assert (mask & changed).sum() >= 0.7 * mask.sum()
    rows = np.nonzero(mask)[0]
    assert rows.mean() > 48  # the base and mast are below the camera: the lower part of the lenses


def test_arm_mask_sees_the_arm_in_the_back_lens(arm0):
    cam = DualFisheye(64)
    mask = arm0.robot_mask(arm0.arm_camera_pose(), cam)
    back, front = mask[:, 64:].mean(), mask[:, :64].mean()
    assert back > 0.02 and back > front  # the camera looks away from the arm's base


def test_objects_can_be_placed_on_the_desk(arm0):
    cam = DualFisheye(64)
    top, h = arm0.layout.desk
    T = np.eye(4)
    T[:3, 3] = (top.center[0], top.y1 + 0.3, h + 0.3)  # in front of the desk, looking along +x
    T[:3, :3] = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera x = world -y: the desk
    empty = arm0.render(T, cam)
    for name in OBJECTS:
        arm0.place_object(name, top.center[0], top.center[1] + 0.15, yaw=0.4)
        placed = arm0.render(T, cam)
        assert np.abs(placed.astype(int) - empty.astype(int)).max(-1).astype(bool).sum() > 10, name
        arm0.park_object(name)
    assert np.array_equal(arm0.render(T, cam), empty)
    with pytest.raises(ValueError, match="unknown object"):
        arm0.place_object("piano", 0.0, 0.0)
    with pytest.raises(ValueError, match="no desk"):
        make_world("wheeled/0").place_object("box", 0.0, 0.0)


def test_the_gripper_shows_where_it_projects():
    """Independent check of the renderer's near clip: each finger tip, a few centimetres from the
    camera, projected through the lens model, lands on an end-effector pixel of the static mask
    (MuJoCo's default near clip of ~13 cm in these worlds had clipped it away)."""
    import torch

    from exdof.control.robot import SimArm
    from exdof.geometry.kinematics import READY

    arm = SimArm(make_world("arm/0"), camera=DualFisheye(64))
    arm.reset(np.array(READY))
    mask = arm.static_mask()
    assert 0.05 < mask.mean() < 0.3
    m, d = arm.world.model, arm.world.data
    T = arm.camera_pose
    for side in "lr":
        g = m.body(f"ur3e_finger{side}").id
        p_world = d.xpos[g] + d.xmat[g].reshape(3, 3) @ np.array([0.0, 0.0, 0.025])  # near the tip
        ray = (np.linalg.inv(T) @ np.append(p_world, 1.0))[:3]  # in the camera body frame
        assert 0.02 < np.linalg.norm(ray) < 0.13  # inside the old clip distance
        lens, pix, valid = arm.camera.project(torch.tensor(ray[None]))
        assert bool(valid[0]) and int(lens[0]) == 0
        u, v = (round(float(c)) for c in pix[0])
        assert v > 32 and u < 64  # the bottom of the front lens
        assert mask[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2].any()
