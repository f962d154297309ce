"""Geometry core: lens models, the dual-fisheye camera (dualfisheye) and its warps (vcr), SE(3) tools, conversions.

Pure, batched torch code with no I/O; it imports nothing of exdof but :mod:`exdof.errors`.
:mod:`exdof.geometry.kinematics` (not re-exported here) holds the UR3e's kinematics in numpy: the
DH table, limits, camera mount, forward and analytic inverse kinematics, shared by the simulator
and the controller.
"""

from exdof.geometry import dualfisheye, lenses, se3
from exdof.geometry.dualfisheye import R_BODY_FROM_FRONT as R_BODY_FROM_FRONT
from exdof.geometry.dualfisheye import DualFisheye as DualFisheye
from exdof.geometry.dualfisheye import Warp as Warp
from exdof.geometry.lenses import LENS_MODELS as LENS_MODELS
from exdof.geometry.lenses import Equidistant as Equidistant
from exdof.geometry.lenses import Equisolid as Equisolid
from exdof.geometry.lenses import KannalaBrandt as KannalaBrandt
from exdof.geometry.lenses import LensModel as LensModel
from exdof.geometry.lenses import Orthographic as Orthographic
from exdof.geometry.lenses import Stereographic as Stereographic
from exdof.geometry.lenses import get_lens as get_lens
from exdof.geometry.se3 import action_to_pose as action_to_pose
from exdof.geometry.se3 import as_pose as as_pose
from exdof.geometry.se3 import axis_angle_to_matrix as axis_angle_to_matrix
from exdof.geometry.se3 import check_rotation as check_rotation
from exdof.geometry.se3 import expand_action as expand_action
from exdof.geometry.se3 import integrate_unicycle as integrate_unicycle
from exdof.geometry.se3 import invert_pose as invert_pose
from exdof.geometry.se3 import make_pose as make_pose
from exdof.geometry.se3 import matrix_to_axis_angle as matrix_to_axis_angle
from exdof.geometry.se3 import matrix_to_rpy as matrix_to_rpy
from exdof.geometry.se3 import mean_rotation as mean_rotation
from exdof.geometry.se3 import planar_to_pose as planar_to_pose
from exdof.geometry.se3 import pose_to_action as pose_to_action
from exdof.geometry.se3 import pose_to_planar as pose_to_planar
from exdof.geometry.se3 import random_rotation as random_rotation
from exdof.geometry.se3 import rotation_angle as rotation_angle
from exdof.geometry.se3 import rotation_between as rotation_between
from exdof.geometry.se3 import rpy_to_matrix as rpy_to_matrix
from exdof.geometry.vcr import VCR as VCR

#: The submodules' public names (each list written once, in its module; the imports above re-export
#: them by redundant alias), and the VCR warp.
__all__ = [*dualfisheye.__all__, *lenses.__all__, *se3.__all__, "VCR"]
