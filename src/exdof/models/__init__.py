"""Models: VUNet-6DoF (image prediction from 6-DoF actions) and the policies (EnvNet, ObjNet,
IL), their losses, and :func:`load` for trained runs."""

from exdof.models.io import CheckpointError, load
from exdof.models.policy import KINDS, Policy, PolicyConfig
from exdof.models.vunet import ARCHS, DepthVUNet, FlowVUNet, VUNet, VUNetConfig, make_vunet

__all__ = [
    "ARCHS",
    "KINDS",
    "CheckpointError",
    "load",
    "DepthVUNet",
    "FlowVUNet",
    "Policy",
    "PolicyConfig",
    "VUNet",
    "VUNetConfig",
    "make_vunet",
]
