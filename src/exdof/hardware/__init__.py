"""Real hardware behind the control system's interfaces: a UR e-series arm over RTDE
(:class:`~exdof.hardware.ur.URArm`, a :class:`~exdof.control.Robot`), its safety limits, a fake
RTDE controller for tests and dry runs, and 360 cameras (THETA S/V/Z1/X, any video source).

Nothing here is imported by the layers below: the controllers and the episode loop see only
:class:`~exdof.control.Robot`. ``ur_rtde`` and OpenCV come with the ``[robot]`` extra.
"""

from exdof.hardware.cameras import Camera, calibrate, check_camera, open_camera
from exdof.hardware.rtde import FakeUR, connect
from exdof.hardware.safety import Plane, SafetyLimits
from exdof.hardware.ur import ServoSettings, URArm

__all__ = [
    "Camera",
    "FakeUR",
    "Plane",
    "SafetyLimits",
    "ServoSettings",
    "URArm",
    "calibrate",
    "check_camera",
    "connect",
    "open_camera",
]
