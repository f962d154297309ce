"""A carried object (``exdof sim collect --carry``): its odometry is the camera's motion relative
to the object, its focus is where the object shows, and training turns it into the RoI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from exdof.cli.main import main
from exdof.data import Dataset, check_dataset
from exdof.data.samples import DEFAULT_ROI, SampleConfig, Windows, augment, roi_centre_ray, roi_mask
from exdof.errors import ConfigError
from exdof.geometry import action_to_pose, planar_to_pose, pose_to_planar
from exdof.sim import make_world
from exdof.sim.carry import CarryConfig, carried_track, paced, seen_from
from exdof.sim.objects import CENTRE_HEIGHT
from exdof.sim.wheeled import ExplorerConfig, camera_mount, explore

RATE = 9.0
SEGMENT = 8


def _poses(planar: np.ndarray, z: float = 0.0) -> np.ndarray:
    """``(T, 4, 4)`` of planar poses ``(T, 3)`` raised to height ``z``."""
    T = planar_to_pose(torch.as_tensor(planar, dtype=torch.float64)).numpy()
    T[:, 2, 3] = z
    return T


def test_the_odometry_is_the_cameras_motion_relative_to_the_object():
    world = make_world("wheeled/0")
    T_c = camera_mount(0.8, 0.3)
    base = explore(world.layout, 60, seed=3, config=ExplorerConfig(rate_hz=RATE), T_c=T_c).base
    cfg = CarryConfig(segment=60)
    track = carried_track(base, T_c, RATE, np.random.default_rng(7), cfg)
    # Independent reference: the camera in the object's frame, from the world poses of both.
    camera = _poses(base) @ T_c
    obj = _poses(track.world, track.z)
    in_object = np.linalg.inv(obj) @ camera
    truth = np.linalg.inv(in_object[:1]) @ in_object  # the relative pose that keeps the object's view
    odo = _poses(track.base_in_object)
    action = np.linalg.inv(T_c) @ (np.linalg.inv(odo[:1]) @ odo) @ T_c  # T_c^-1 T_ad T_c, as for any wheeled data
    np.testing.assert_allclose(action, truth, atol=1e-10)
    # The focus is the object's middle in the camera frame, within the configured distances.
    centre = obj @ np.array([0.0, 0.0, CENTRE_HEIGHT[track.object], 1.0])
    np.testing.assert_allclose(track.focus, (np.linalg.inv(camera) @ centre[..., None])[:, :3, 0], atol=1e-10)
    dist = np.linalg.norm(track.focus, axis=1)
    assert cfg.distance[0] - cfg.radius <= dist.min() and dist.max() <= cfg.distance[1] + cfg.radius
    # It wanders (against the scene) within its radius and turn.
    in_base = np.linalg.inv(_poses(base)) @ obj
    shift = np.linalg.norm(in_base[:, :2, 3] - in_base[:1, :2, 3], axis=1)
    assert 0.01 < shift.max() <= cfg.radius + 1e-9
    turn = np.angle(np.exp(1j * (track.world[:, 2] - base[:, 2] - (track.world[0, 2] - base[0, 2]))))
    assert np.abs(turn).max() <= cfg.yaw + 1e-9


def test_carry_config_is_checked():
    with pytest.raises(ConfigError, match="reach the camera"):
        CarryConfig(distance=(0.05, 0.3), radius=0.08)
    with pytest.raises(ConfigError, match="segment"):
        CarryConfig(segment=1)


@pytest.fixture(scope="module")
def carried(tmp_path_factory):
    out = tmp_path_factory.mktemp("carry") / "gs_carry"
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/0", "--frames", str(2 * SEGMENT + 3)]
    args += ["--size", "32", "--rate", str(RATE), "--camera-pitch", "0.3", "--carry", str(SEGMENT), "--out", str(out)]
    assert main(args) == 0
    return out, args


def _replay(out):
    """The carried fixture's dataset, mount ``T_c``, world, camera and the explorer's base poses
    (the run it recorded, drawn again)."""
    ds = Dataset(out)
    T_c = np.asarray(ds.meta["T_c"])
    world = make_world("wheeled/0")
    cam = Windows(out, horizon=2).camera
    base = explore(world.layout, 2 * SEGMENT + 3, seed=0, config=ExplorerConfig(rate_hz=RATE), T_c=T_c).base
    return ds, T_c, world, cam, base


def test_collection_writes_one_episode_per_segment_with_the_object_at_its_focus(carried, capsys):
    out, args = carried
    ds, T_c, world, cam, base = _replay(out)
    assert len(ds) == 2 and ds.meta["carry"]["segment"] == SEGMENT  # the 3 frames left over are dropped
    assert check_dataset(out) == ([], [])
    for k in range(2):
        ep = ds.episode(k)
        track = carried_track(base[k * SEGMENT : (k + 1) * SEGMENT], T_c, RATE, np.random.default_rng([0, k]))
        assert ep.attrs["object"] == track.object
        np.testing.assert_allclose(ep["base_pose"][...], track.base_in_object)
        np.testing.assert_allclose(ep["focus"][...], track.focus)
        # The frame is the world rendered with the object at its pose (place, height, heading),
        # and the object shows where the focus projects: the pixels that differ from the same
        # frame rendered without it surround that point.
        i = SEGMENT // 2
        x, y, yaw = base[k * SEGMENT + i]
        T = world.set_wheeled_pose(x, y, yaw, T_c)
        world.place_object(track.object, *track.world[i], z=track.z)
        np.testing.assert_array_equal(ep["images"][i], world.render(T, cam))
        world.park_object(track.object)
        empty = world.render(T, cam).astype(int)
        changed = np.abs(ep["images"][i].astype(int) - empty).sum(-1) > 30
        assert changed.sum() >= 4
        _, pix, ok = cam.project(torch.as_tensor(track.focus[i], dtype=torch.float32)[None])
        assert bool(ok[0])
        ys, xs = np.nonzero(changed)
        assert np.hypot(xs.mean() + 0.5 - float(pix[0, 0]), ys.mean() + 0.5 - float(pix[0, 1])) < 3.0
    capsys.readouterr()
    assert main(args) == 0
    assert "wheeled/0: skipped" in capsys.readouterr().out


def test_training_turns_the_carried_object_into_the_roi(carried):
    out, _ = carried
    w = Windows(out, horizon=4, stride=1)
    batch = torch.utils.data.default_collate([w[i] for i in range(len(w))])
    cfg = SampleConfig(horizon=4, mode="gs+", roi=DEFAULT_ROI)
    s = augment(batch, cfg, None, torch.Generator().manual_seed(0), camera=w.camera)
    f = batch["focus"].double()
    ahead = (f / f.norm(dim=-1, keepdim=True)).mean(1)
    seen = (s["rotation"].double().transpose(1, 2) @ ahead[..., None])[..., 0]  # in the virtual camera
    r = roi_centre_ray(w.camera, DEFAULT_ROI)
    np.testing.assert_allclose((seen / seen.norm(dim=-1, keepdim=True)).numpy(), r.expand_as(seen).numpy(), atol=1e-5)
    # In the virtual views the object lies in the RoI: its projection, frame by frame.
    region = roi_mask(w.camera, DEFAULT_ROI)
    inside = []
    for b in range(f.shape[0]):
        for t in range(f.shape[1]):
            v = s["rotation"][b].T @ f[b, t].float()
            _, pix, ok = w.camera.project(v[None])
            px, py = (int(c) for c in pix[0])
            inside.append(bool(ok[0]) and bool(region[py, px]))
    assert np.mean(inside) > 0.9
    # The labels are the virtual camera's motion relative to the object (the odometry's).
    T = torch.eye(4, dtype=torch.float64).repeat(f.shape[0], 1, 1)
    T[:, :3, :3] = s["rotation"].double()
    odo = planar_to_pose(batch["base_pose"].double()) @ torch.as_tensor(Dataset(out).meta["T_c"], dtype=torch.float64)
    virtual = odo @ T[:, None]
    truth = torch.linalg.inv(virtual[:, :1]) @ virtual[:, 1:]
    np.testing.assert_allclose(action_to_pose(s["actions"].double()).numpy(), truth.numpy(), atol=1e-5)


def test_carried_windows_are_objnet_data(carried):
    out, _ = carried
    w = Windows(out, horizon=4, stride=1)
    batch = torch.utils.data.default_collate([w[0], w[1]])
    with pytest.raises(ValueError, match="carried object"):
        augment(batch, SampleConfig(horizon=4, mode="gs+"), None, torch.Generator().manual_seed(0), camera=w.camera)


def test_a_still_segment_holds_the_robot_and_moves_the_object(tmp_path):
    out = tmp_path / "still"
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/1", "--frames", "12", "--size", "16"]
    assert main([*args, "--rate", str(RATE), "--carry", "6", "--carry-still", "1", "--out", str(out)]) == 0
    ds = Dataset(out)
    assert len(ds) == 2 and ds.meta["carry"]["still"] == 1.0
    for k in range(2):
        ep = ds.episode(k)
        C = ep["camera_pose"][...]
        np.testing.assert_array_equal(C, np.broadcast_to(C[:1], C.shape))  # the scene is still
        assert not ep["commands"][...].any()
        assert np.ptp(ep["focus"][...], axis=0).max() > 1e-3  # the object wanders in the view
        assert np.ptp(ep["base_pose"][...], axis=0).max() > 1e-3  # and the odometry with it


def test_a_mixed_batch_aims_only_the_carried_windows_and_plain_batches_draw_as_before(carried, tmp_path):
    out, _ = carried
    plain = tmp_path / "plain"
    assert main(["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/2", "--frames", "8", "--size", "32",
                 "--camera-pitch", "0.3", "--out", str(plain)]) == 0  # fmt: skip
    a, b = Windows(out, horizon=4, stride=1), Windows(plain, horizon=4, stride=1)
    cfg = SampleConfig(horizon=4, mode="gs+", roi=DEFAULT_ROI)
    mixed = torch.utils.data.default_collate([a[0], b[0], a[3], b[2]])
    none = {**mixed, "focus": torch.full_like(mixed["focus"], torch.nan)}
    got = augment(mixed, cfg, None, torch.Generator().manual_seed(5), camera=a.camera)
    drawn = augment(none, cfg, None, torch.Generator().manual_seed(5), camera=a.camera)
    plain_rows = [1, 3]
    torch.testing.assert_close(got["rotation"][plain_rows], drawn["rotation"][plain_rows], rtol=0, atol=0)
    torch.testing.assert_close(got["images"][plain_rows], drawn["images"][plain_rows], rtol=0, atol=0)
    assert (got["rotation"][[0, 2]] - drawn["rotation"][[0, 2]]).abs().max() > 0.1
    # A batch without any focus draws exactly what it drew before focus existed.
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    old = {k: v for k, v in none.items() if k != "focus"}
    x, y = augment(none, cfg, None, g1, camera=a.camera), augment(old, cfg, None, g2, camera=a.camera)
    torch.testing.assert_close(x["rotation"], y["rotation"], rtol=0, atol=0)
    assert torch.equal(g1.get_state(), g2.get_state())


def test_carried_data_is_refused_where_its_odometry_would_be_misread(carried):
    out, _ = carried
    w = Windows(out, horizon=4, stride=1)
    batch = torch.utils.data.default_collate([w[0], w[1]])
    with pytest.raises(ValueError, match="carried object"):
        augment(batch, SampleConfig(horizon=4, mode="arm", roi=DEFAULT_ROI), None, torch.Generator(), camera=w.camera)
    from exdof.data.lerobot import export_lerobot

    with pytest.raises(ValueError, match="carried object"):
        export_lerobot(out, out.parent / "lerobot", mode="gs+")


def test_a_carried_dataset_previews_with_its_object_in_the_roi(carried, tmp_path):
    from exdof.data.report import preview_figure

    out, _ = carried
    assert preview_figure(out, tmp_path / "preview.png", horizon=4).stat().st_size > 0


def test_the_object_disk_holds_the_rendered_object(carried):
    """``object_disk`` about a frame's focus holds the pixels where the rendered object differs
    from the same frame rendered without it, and little else."""
    from exdof.data.samples import object_disk

    out, _ = carried
    ds, T_c, world, cam, base = _replay(out)
    for k in range(2):
        ep = ds.episode(k)
        i = SEGMENT // 2
        T = world.set_wheeled_pose(*base[k * SEGMENT + i], T_c)  # the objects are parked
        empty = world.render(T, cam).astype(int)
        changed = np.abs(ep["images"][i].astype(int) - empty).sum(-1) > 30
        focus = torch.as_tensor(ep["focus"][i], dtype=torch.float64)[None, None]
        disk = object_disk(cam, focus, torch.eye(3, dtype=torch.float64)[None], 0.08)[0, 0].numpy()
        assert changed.sum() >= 4 and (changed & disk).sum() >= 0.9 * changed.sum()
        assert disk.sum() <= 4 * changed.sum()
        small = object_disk(cam, focus, torch.eye(3, dtype=torch.float64)[None], 0.04)[0, 0].numpy()
        assert 0 < small.sum() < disk.sum() and not (small & ~disk).any()


def test_roi_object_puts_the_carried_windows_loss_on_their_object(carried, tmp_path):
    """With ``roi_object`` a carried window's loss region in each frame is its object's disk in
    the virtual camera (it holds the projection of the rotated focus; the static masks still
    apply); a plain window keeps the RoI, and nothing else of the sample changes."""
    from exdof.data.samples import object_disk

    out, _ = carried
    plain = tmp_path / "plain"
    assert main(["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/2", "--frames", "8", "--size", "32",
                 "--camera-pitch", "0.3", "--out", str(plain)]) == 0  # fmt: skip
    a, b = Windows(out, horizon=4, stride=1), Windows(plain, horizon=4, stride=1)
    batch = torch.utils.data.default_collate([a[0], b[0], a[3], b[2]])
    cfg = SampleConfig(horizon=4, mode="gs+", roi=DEFAULT_ROI)
    base = augment(batch, cfg, None, torch.Generator().manual_seed(5), camera=a.camera)
    cfg_o = SampleConfig(horizon=4, mode="gs+", roi=DEFAULT_ROI, roi_object=0.1)
    got = augment(batch, cfg_o, None, torch.Generator().manual_seed(5), camera=a.camera)
    for key in ("images", "actions", "mask", "rotation"):
        torch.testing.assert_close(got[key], base[key], rtol=0, atol=0)
    assert torch.equal(got["roi"][[1, 3]], base["roi"][[1, 3]])
    f = batch["focus"].double()
    for row in (0, 2):
        R = got["rotation"][row].double()
        assert torch.equal(got["roi"][row], got["mask"][row] & object_disk(a.camera, f[row][None], R[None], 0.1)[0])
        assert not torch.equal(got["roi"][row], base["roi"][row])
        for t in range(f.shape[1]):
            _, pix, ok = a.camera.project((R.T @ f[row, t]).float()[None])
            px, py = (int(c) for c in pix[0])
            assert bool(ok[0]) and bool(object_disk(a.camera, f[row, t][None, None], R[None], 0.1)[0, 0, py, px])
    with pytest.raises(ConfigError, match="roi_object"):
        SampleConfig(roi=DEFAULT_ROI, roi_object=-0.1)
    with pytest.raises(ConfigError, match="needs an RoI"):
        SampleConfig(roi_object=0.1)
    from exdof.train import resolve

    kw = {"data": ("d",), "out": "o", "vunet": "v"}
    assert resolve("objnet", "tiny", roi_object=0.1, **kw).sample.roi_object == 0.1
    with pytest.raises(ConfigError, match="a setting of objnet"):
        resolve("envnet", "tiny", roi_object=0.1, roi=DEFAULT_ROI, **kw)


def test_paced_scales_the_motion_from_the_first_pose():
    """``paced``: the relative planar pose of every frame to the first is ``pace`` times the
    explored one (translation in the first base frame, heading), and 1 leaves the path."""
    rng = np.random.default_rng(0)
    base = np.cumsum(rng.normal(0, [0.05, 0.05, 0.2], (20, 3)), 0) + np.array([1.0, -2.0, 3.0])
    np.testing.assert_allclose(paced(base, 1.0)[:, :2], base[:, :2], atol=1e-12)

    def rel(b: np.ndarray) -> np.ndarray:
        T = planar_to_pose(torch.as_tensor(b))
        return pose_to_planar(torch.linalg.inv(T[:1]) @ T).numpy()

    full, half = rel(base), rel(paced(base, 0.5))
    np.testing.assert_allclose(half[:, :2], 0.5 * full[:, :2], atol=1e-12)
    np.testing.assert_allclose(half[:, 2], 0.5 * np.angle(np.exp(1j * full[:, 2])), atol=1e-12)
    with pytest.raises(ConfigError, match="pace"):
        CarryConfig(pace=0.0)
    for bad in (-0.1, 1.0):
        with pytest.raises(ConfigError, match="still_pace"):
            CarryConfig(still_pace=bad)


def test_a_creeping_segment_moves_the_robot_at_its_pace(tmp_path):
    out, slow = tmp_path / "move", tmp_path / "slow"
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/1", "--frames", "12", "--size", "16"]
    assert main([*args, "--rate", str(RATE), "--carry", "6", "--out", str(out)]) == 0
    assert main([*args, "--rate", str(RATE), "--carry", "6", "--carry-pace", "0.25", "--out", str(slow)]) == 0
    a, b = Dataset(out), Dataset(slow)
    assert b.meta["carry"]["pace"] == 0.25
    for k in range(2):
        assert a.episode(k).attrs["object"] == b.episode(k).attrs["object"]
        # The base's motion from the segment's first frame (camera poses T_world_from_camera T_c^-1).
        moved = []
        for ds in (a, b):
            C = torch.as_tensor(ds.episode(k)["camera_pose"][...])
            base = C @ torch.linalg.inv(torch.as_tensor(ds.meta["T_c"], dtype=C.dtype))
            moved.append(pose_to_planar(torch.linalg.inv(base[:1]) @ base).numpy())
        assert np.abs(moved[0]).max() > 1e-3
        np.testing.assert_allclose(moved[1], 0.25 * moved[0], atol=1e-6)


def test_the_tray_lies_under_a_still_object_and_changes_nothing_else(tmp_path):
    """``--carry-tray``: a still episode's object stands on the tray (its frames show it where
    the same collection without it shows the world behind), its labels, focus and object are
    those of the collection without it, and a parked tray leaves the world's render as it was."""
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/1", "--frames", "12", "--size", "32"]
    args += ["--rate", str(RATE), "--carry", "6", "--carry-still", "1"]
    plain, tray = tmp_path / "plain", tmp_path / "tray"
    assert main([*args, "--out", str(plain)]) == 0
    assert main([*args, "--carry-tray", "--out", str(tray)]) == 0
    a, b = Dataset(plain), Dataset(tray)
    assert b.meta["carry"]["tray"] is True
    for k in range(2):
        ea, eb = a.episode(k), b.episode(k)
        for key in ("base_pose", "focus", "camera_pose"):
            np.testing.assert_array_equal(ea[key][...], eb[key][...])
        changed = np.abs(ea["images"][...].astype(int) - eb["images"][...].astype(int)).sum(-1) > 30
        assert changed[0].sum() >= 10  # the tray shows
        # The tray is fixed in the world and the robot still: it shows in the same pixels in every frame
        # but where the object passes over it.
        assert (changed.all(0) | ~changed.any(0)).mean() > 0.95
    world = make_world("wheeled/1")
    T = world.set_wheeled_pose(0.0, 0.0, 0.0, np.asarray(a.meta["T_c"]))
    cam = Windows(plain, horizon=2).camera
    before = world.render(T, cam)
    world.place_tray(0.3, 0.0, 0.7)
    assert not np.array_equal(world.render(T, cam), before)
    world.park_tray()
    np.testing.assert_array_equal(world.render(T, cam), before)


def test_seen_from_another_path_keeps_the_object_in_the_world():
    """``seen_from``: the odometry and focus of a still robot's object, seen from a creeping
    path, against the camera in the object's frame from both world poses (as the first test),
    and the path the track was made on gives the track back."""
    world = make_world("wheeled/0")
    T_c = camera_mount(0.9, 0.0)
    base = explore(world.layout, 40, seed=5, config=ExplorerConfig(rate_hz=RATE), T_c=T_c).base
    still = np.repeat(base[:1], len(base), 0)
    track = carried_track(still, T_c, RATE, np.random.default_rng(2), CarryConfig(segment=40, radius=0.12))
    same = seen_from(track, still, T_c)
    np.testing.assert_allclose(same.base_in_object, track.base_in_object, atol=1e-12)
    np.testing.assert_allclose(same.focus, track.focus, atol=1e-12)
    creep = paced(base, 0.1)
    seen = seen_from(track, creep, T_c)
    np.testing.assert_array_equal(seen.world, track.world)
    camera = _poses(creep) @ T_c
    obj = _poses(track.world, track.z)
    in_object = np.linalg.inv(obj) @ camera
    odo = _poses(seen.base_in_object)
    action = np.linalg.inv(T_c) @ (np.linalg.inv(odo[:1]) @ odo) @ T_c
    np.testing.assert_allclose(action, np.linalg.inv(in_object[:1]) @ in_object, atol=1e-10)
    centre = obj @ np.array([0.0, 0.0, CENTRE_HEIGHT[track.object], 1.0])
    np.testing.assert_allclose(seen.focus, (np.linalg.inv(camera) @ centre[..., None])[:, :3, 0], atol=1e-10)
    assert np.abs(seen.focus - track.focus).max() > 0.005  # the robot moved: the object shifts in the view


def test_a_still_segment_with_a_pace_creeps_past_the_object_where_it_stands(tmp_path):
    """``--carry-still-pace``: in still episodes the robot creeps at the pace of its explored
    motion, and the object is where the same episode without the pace has it in the world."""
    args = ["sim", "collect", "--robot", "wheeled", "--worlds", "wheeled/1", "--frames", "12", "--size", "16"]
    args += ["--rate", str(RATE), "--carry", "6"]
    move, still, creep = tmp_path / "move", tmp_path / "still", tmp_path / "creep"
    assert main([*args, "--out", str(move)]) == 0
    assert main([*args, "--carry-still", "1", "--out", str(still)]) == 0
    assert main([*args, "--carry-still", "1", "--carry-still-pace", "0.25", "--out", str(creep)]) == 0
    m, a, b = Dataset(move), Dataset(still), Dataset(creep)
    assert b.meta["carry"]["still_pace"] == 0.25
    T_c = torch.as_tensor(b.meta["T_c"], dtype=torch.float64)

    def base_and_object(ds, k):
        ep = ds.episode(k)
        B = torch.as_tensor(ep["camera_pose"][...]) @ torch.linalg.inv(T_c)  # base in the world (T, 4, 4)
        return B, B @ torch.linalg.inv(planar_to_pose(torch.as_tensor(ep["base_pose"][...])))

    for k in range(2):
        assert a.episode(k).attrs["object"] == b.episode(k).attrs["object"]
        (Bm, _), (_, Oa), (Bb, Ob) = base_and_object(m, k), base_and_object(a, k), base_and_object(b, k)
        np.testing.assert_allclose(Ob.numpy(), Oa.numpy(), atol=1e-9)  # the object, where it stands
        explored = pose_to_planar(torch.linalg.inv(Bm[:1]) @ Bm).numpy()
        crept = pose_to_planar(torch.linalg.inv(Bb[:1]) @ Bb).numpy()
        assert np.abs(explored).max() > 1e-3
        np.testing.assert_allclose(crept, 0.25 * explored, atol=1e-6)
        np.testing.assert_allclose(b.episode(k)["commands"][...], 0.25 * m.episode(k)["commands"][...])
