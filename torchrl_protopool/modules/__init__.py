"""Policies: the teacher wrapper, the prototype head, Shared-PW-Net and its baselines.

Modules know no datasets and no training: they map tensordicts to tensordicts.
"""

from torchrl_protopool.modules.baselines import BCMLP, MLPHead, PWNet, PWNetStar, slots_from_weight
from torchrl_protopool.modules.policy import (
    SpecMismatchError,
    StudentPolicy,
    check_action_spec,
    default_activations,
    module_device,
)
from torchrl_protopool.modules.prototype_head import PrototypeHead
from torchrl_protopool.modules.shared_pwnet import SharedPWNet, default_size
from torchrl_protopool.modules.similarity import (
    ACTIVATIONS,
    PerPrototypeProjection,
    activation,
    default_projection,
    log_similarity,
)
from torchrl_protopool.modules.teacher import ActionClip, Teacher, TeacherSplitError, action_index, wrap_teacher

__all__ = [
    "ACTIVATIONS",
    "BCMLP",
    "ActionClip",
    "MLPHead",
    "PWNet",
    "PWNetStar",
    "PerPrototypeProjection",
    "PrototypeHead",
    "SharedPWNet",
    "SpecMismatchError",
    "StudentPolicy",
    "Teacher",
    "TeacherSplitError",
    "action_index",
    "activation",
    "check_action_spec",
    "default_activations",
    "default_projection",
    "default_size",
    "log_similarity",
    "module_device",
    "slots_from_weight",
    "wrap_teacher",
]
