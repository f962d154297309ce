"""exdof: 6-DoF vision-based control trained from 3-DoF wheeled-robot data by virtual camera
rotation of dual-fisheye images (Tahara & Hirose, "Ex-DoF", arXiv 2111.12213).

The public geometry API lives at the top level::

    import exdof
    cam = exdof.DualFisheye(128)
    rotated = cam.rotate(images, R)
    T_a = exdof.expand_action(T_ad, R, T_c)

So do the errors it raises (:mod:`exdof.errors`): ``except exdof.ExdofError`` catches every one,
``except exdof.ConfigError`` a bad setting, and so on.
"""

from exdof import errors
from exdof._version import __version__
from exdof.errors import CameraError as CameraError
from exdof.errors import CheckpointError as CheckpointError
from exdof.errors import ConfigError as ConfigError
from exdof.errors import ControllerError as ControllerError
from exdof.errors import DatasetError as DatasetError
from exdof.errors import EvalError as EvalError
from exdof.errors import ExdofError as ExdofError
from exdof.errors import ImageFileError as ImageFileError
from exdof.errors import LensModelError as LensModelError
from exdof.errors import MissingFileError as MissingFileError
from exdof.errors import RenderError as RenderError
from exdof.errors import RobotError as RobotError
from exdof.errors import RobotStopped as RobotStopped
from exdof.errors import RotationError as RotationError
from exdof.errors import SafetyViolation as SafetyViolation
from exdof.errors import ShapeError as ShapeError
from exdof.errors import TrainError as TrainError
from exdof.errors import UnknownKeyError as UnknownKeyError
from exdof.errors import WorldError as WorldError

#: The geometry API and the shipped weights, imported on first use (``exdof.DualFisheye``): the
#: ``exdof`` command starts without torch, so a command that fails early (a wrong address, a
#: missing file) fails at once.
_LAZY = {
    **{
        name: "exdof.geometry"
        for name in (
            "DualFisheye",
            "KannalaBrandt",
            "LensModel",
            "Warp",
            "action_to_pose",
            "expand_action",
            "get_lens",
            "integrate_unicycle",
            "matrix_to_rpy",
            "planar_to_pose",
            "pose_to_action",
            "random_rotation",
            "rotation_angle",
            "rpy_to_matrix",
        )
    },
    "pretrained_runs": "exdof.models.pretrained",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'exdof' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [*errors.__all__, "__version__", *sorted(_LAZY)]  # the errors, the version, the lazy API
