"""Putting a real (or fake) arm together from the command line's settings: :func:`open_arm`.

``host`` is the UR controller's address, or ``fake``: a :class:`~exdof.hardware.rtde.FakeUR`
behind the same ``ur_rtde`` methods, in a simulated world (``world``) that stands in for the cell:
its renders are the camera (``--camera sim``) and its contacts the cell's collision model. Safety
limits and the camera mount come from JSON files (docs/real-robot.md):

- safety: any :class:`~exdof.hardware.safety.SafetyLimits` field, e.g. ``{"joint_speed": [0.5,
  0.5, 0.5, 1, 1, 1], "workspace": [[-0.5, -0.5, 0.0], [0.5, 0.5, 0.7]], "planes": [{"normal":
  [0, 0, 1], "offset": 0.0, "name": "desk"}]}``;
- mount: ``{"T_flange_from_camera": 4x4}`` (m), as measured.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from exdof.errors import ConfigError, MissingFileError, ShapeError
from exdof.geometry.kinematics import READY, T_FLANGE_FROM_CAMERA, ur_model
from exdof.hardware.cameras import open_camera
from exdof.hardware.rtde import FakeUR, connect
from exdof.hardware.safety import Plane, SafetyLimits
from exdof.hardware.ur import ServoSettings, URArm

__all__ = ["ArmSettings", "load_mount", "load_safety", "open_arm"]


@dataclass(frozen=True)
class ArmSettings:
    """What :func:`open_arm` builds: the ``host`` (or ``fake``), the ``camera`` spec
    (:func:`~exdof.hardware.cameras.open_camera`) and its ``camera_file``, the arm ``model``, the
    ``safety`` and ``mount`` files, the fake's ``world`` and start ``joints``, ``dry_run``."""

    host: str
    camera: str
    camera_file: str | None = None
    model: str = "ur3e"
    safety: str | None = None
    mount: str | None = None
    world: str = "arm/0"
    joints: tuple[float, ...] | None = None
    dry_run: bool = False
    frequency: float = 500.0


def _read_json(path: str | Path, what: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"no {what} file {path} (docs/real-robot.md shows one)")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path} is not JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: a {what} file holds one JSON object")
    return doc


def load_safety(path: str | Path | None, model: str = "ur3e") -> SafetyLimits:
    """:class:`SafetyLimits` for ``model`` from a JSON file of its fields (``None``: the defaults)."""
    if path is None:
        return SafetyLimits(model=ur_model(model))
    doc = _read_json(path, "safety")
    known = {f.name for f in fields(SafetyLimits) if f.init} - {"model"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown safety settings {unknown}; known: {sorted(known)}")
    if "planes" in doc:
        doc["planes"] = tuple(
            Plane(tuple(p["normal"]), float(p["offset"]), p.get("name", "plane")) for p in doc["planes"]
        )
    for k in ("joint_limits", "workspace"):
        if k in doc:
            doc[k] = tuple(tuple(v) for v in doc[k])
    for k in ("joint_speed", "joint_acceleration"):
        if k in doc:
            doc[k] = tuple(doc[k])
    return SafetyLimits(model=ur_model(model), **doc)


def load_mount(path: str | Path | None) -> np.ndarray:
    """``T_flange_from_camera`` ``(4, 4)`` from a mount file (``None``: the simulated UR3e's)."""
    if path is None:
        return T_FLANGE_FROM_CAMERA.copy()
    T = np.asarray(_read_json(path, "mount").get("T_flange_from_camera"), dtype=np.float64)
    if (
        T.shape != (4, 4)
        or not np.allclose(T[3], [0, 0, 0, 1])
        or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    ):
        raise ShapeError(f"{path}: T_flange_from_camera must be a 4x4 rigid transform (m), got {T.tolist()}")
    return T


def open_arm(settings: ArmSettings, size: int = 64, confirm=None) -> URArm:
    """The :class:`URArm` the settings describe (``confirm``: asked before the first motion). On
    ``host="fake"`` it also has ``fake`` (the :class:`~exdof.hardware.rtde.FakeUR`) and ``sim``
    (the :class:`~exdof.control.SimArm` of ``world`` that renders its views).

    Raises:
        RobotError: nothing answers at ``host`` (within a second, naming the address).
    """
    s = settings
    safety = load_safety(s.safety, s.model)
    mount = load_mount(s.mount)
    servo = ServoSettings(frequency=s.frequency)
    kw = dict(safety=safety, T_flange_from_camera=mount, servo=servo, dry_run=s.dry_run, confirm=confirm)
    if s.host != "fake":
        if s.camera.split(":")[0] == "sim":
            raise ConfigError("--camera sim renders a simulated world: it goes with --host fake")
        receive, control = connect(s.host, servo.frequency)  # first: a wrong address fails at once
        try:
            camera = open_camera(s.camera, size, s.camera_file)
        except BaseException:
            receive.disconnect()
            control.disconnect()
            raise
        return URArm(receive, control, camera, **kw)
    import exdof.sim  # noqa: F401  (headless GL before MuJoCo)
    from exdof.control.robot import SimArm
    from exdof.sim import make_world

    if s.model != "ur3e":
        raise ConfigError(f"the fake arm is the simulated UR3e, not a {s.model}")
    from exdof.geometry import DualFisheye

    sim = SimArm(make_world(s.world), camera=DualFisheye(size))
    fake = FakeUR(q=np.array(s.joints if s.joints is not None else READY), frequency=s.frequency)

    def render() -> np.ndarray:  # the world seen from the fake's joints
        sim.reset(fake.q)
        return sim.image()

    if s.camera.split(":")[0] == "sim":
        from exdof.hardware.cameras import Camera

        camera = Camera("sim", render, sim.camera)
    else:
        camera = open_camera(s.camera, size, s.camera_file)
    kw["T_world_from_base"] = sim.T_world_from_base
    arm = URArm(fake.receive, fake.control, camera, collision=sim.in_collision, **kw)
    arm.fake, arm.sim = fake, sim
    return arm
