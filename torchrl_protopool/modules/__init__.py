from torchrl_protopool.modules.baselines import BCMLP, MLPHead, PWNet, PWNetStar, select_pwnet_prototypes
from torchrl_protopool.modules.policy import PROTOPOOL_KEY, SpecMismatchError, StudentPolicy, check_action_spec
from torchrl_protopool.modules.prototype_head import (
    PerPrototypeProjection,
    PrototypeHead,
    default_projection,
    log_similarity,
)
from torchrl_protopool.modules.shared_pwnet import SharedPWNet
from torchrl_protopool.modules.teacher import Teacher, TeacherSplitError, wrap_teacher

__all__ = [
    "BCMLP",
    "PROTOPOOL_KEY",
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
    "check_action_spec",
    "default_projection",
    "log_similarity",
    "select_pwnet_prototypes",
    "wrap_teacher",
]
