from torchrl_protopool.modules.prototype_head import PrototypeHead, default_projection, log_similarity
from torchrl_protopool.modules.shared_pwnet import PROTOPOOL_KEY, SharedPWNet, SpecMismatchError, check_action_spec
from torchrl_protopool.modules.teacher import Teacher, TeacherSplitError, wrap_teacher

__all__ = [
    "PROTOPOOL_KEY",
    "PrototypeHead",
    "SharedPWNet",
    "SpecMismatchError",
    "Teacher",
    "TeacherSplitError",
    "check_action_spec",
    "default_projection",
    "log_similarity",
    "wrap_teacher",
]
