"""Geometry core: lens models, the dual-fisheye camera (dualfisheye) and its warps (vcr), SE(3) tools, conversions.

Pure, batched torch code with no I/O; it imports nothing of exdof but :mod:`exdof.errors`.
:mod:`exdof.geometry.kinematics` (not re-exported here) holds the UR3e's kinematics in numpy: the
DH table, limits, camera mount, forward and analytic inverse kinematics, shared by the simulator
and the controller.
"""

from exdof.geometry.dualfisheye import R_BODY_FROM_FRONT, DualFisheye, Warp
from exdof.geometry.lenses import (
    LENS_MODELS,
    Equidistant,
    Equisolid,
    KannalaBrandt,
    LensModel,
    Orthographic,
    Stereographic,
    get_lens,
)
from exdof.geometry.se3 import (
    action_to_pose,
    as_pose,
    axis_angle_to_matrix,
    check_rotation,
    expand_action,
    integrate_unicycle,
    invert_pose,
    make_pose,
    matrix_to_rpy,
    planar_to_pose,
    pose_to_action,
    random_rotation,
    rotation_angle,
    rpy_to_matrix,
)
from exdof.geometry.vcr import VCR

__all__ = [
    "LENS_MODELS",
    "R_BODY_FROM_FRONT",
    "DualFisheye",
    "Equidistant",
    "Equisolid",
    "KannalaBrandt",
    "LensModel",
    "Orthographic",
    "Stereographic",
    "VCR",
    "Warp",
    "action_to_pose",
    "as_pose",
    "axis_angle_to_matrix",
    "check_rotation",
    "expand_action",
    "get_lens",
    "integrate_unicycle",
    "invert_pose",
    "make_pose",
    "matrix_to_rpy",
    "planar_to_pose",
    "pose_to_action",
    "random_rotation",
    "rotation_angle",
    "rpy_to_matrix",
]
