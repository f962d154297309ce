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

from exdof._version import __version__
from exdof.errors import (
    CheckpointError,
    ConfigError,
    ControllerError,
    DatasetError,
    EvalError,
    ExdofError,
    ImageFileError,
    LensModelError,
    MissingFileError,
    RenderError,
    RobotError,
    RotationError,
    ShapeError,
    TrainError,
    UnknownKeyError,
    WorldError,
)
from exdof.geometry import (
    DualFisheye,
    KannalaBrandt,
    LensModel,
    Warp,
    action_to_pose,
    expand_action,
    get_lens,
    integrate_unicycle,
    matrix_to_rpy,
    planar_to_pose,
    pose_to_action,
    random_rotation,
    rotation_angle,
    rpy_to_matrix,
)
from exdof.models.pretrained import pretrained_runs

__all__ = [
    "CheckpointError",
    "ConfigError",
    "ControllerError",
    "DatasetError",
    "DualFisheye",
    "EvalError",
    "ExdofError",
    "ImageFileError",
    "KannalaBrandt",
    "LensModel",
    "LensModelError",
    "MissingFileError",
    "RenderError",
    "RobotError",
    "RotationError",
    "ShapeError",
    "TrainError",
    "UnknownKeyError",
    "Warp",
    "WorldError",
    "__version__",
    "action_to_pose",
    "expand_action",
    "get_lens",
    "integrate_unicycle",
    "matrix_to_rpy",
    "planar_to_pose",
    "pose_to_action",
    "pretrained_runs",
    "random_rotation",
    "rotation_angle",
    "rpy_to_matrix",
]
