"""torchrl-protopool: distil any TorchRL actor into a self-interpretable prototype policy.

The names below are the ones a run needs, in the order it uses them: an env and a teacher
(:func:`make_env`, :func:`load_named_teacher` or :func:`wrap_teacher` on your own actor), its
dataset (:func:`collect_teacher_dataset`, :class:`TeacherDataset`), a student
(:class:`SharedPWNet` or a baseline), its objective (:class:`PrototypeDistillationLoss`), the
training loop (:class:`Distiller`, :class:`OnlineDistiller`; :class:`PoolSizeSearch` finds the
size of the pool), the evaluation (:func:`evaluate`) and the explanations
(:mod:`torchrl_protopool.explain`). The layers' own helpers stay in their subpackages
(``modules``, ``objectives``, ``data``, ``training``, ``explain``, ``teachers``); the
tensordict keys are in :mod:`torchrl_protopool.keys`.
"""

from torchrl_protopool import keys
from torchrl_protopool.checkpoint import CheckpointError
from torchrl_protopool.data import DatasetError, TeacherDataset, collect_teacher_dataset, select_pwnet_prototypes
from torchrl_protopool.envs import make_env
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.evaluation import evaluate
from torchrl_protopool.explain import explain_decisions, interpretability_metrics, write_report
from torchrl_protopool.modules import (
    BCMLP,
    PWNet,
    PWNetStar,
    SharedPWNet,
    SpecMismatchError,
    StudentPolicy,
    Teacher,
    TeacherSplitError,
    wrap_teacher,
)
from torchrl_protopool.objectives import PrototypeDistillationLoss
from torchrl_protopool.teachers import load_named_teacher
from torchrl_protopool.training import (
    DistillConfig,
    Distiller,
    GumbelSchedule,
    NonFiniteLossError,
    OnlineConfig,
    OnlineDistiller,
    PoolSizeSearch,
    PushSchedule,
    SizeSearchConfig,
)

__version__ = "0.1.0"

__all__ = [  # noqa: RUF022 (in the order a run uses them, not alphabetical)
    # an env and a teacher
    "make_env",
    "load_named_teacher",
    "wrap_teacher",
    "Teacher",
    "TeacherSplitError",
    # its dataset
    "collect_teacher_dataset",
    "TeacherDataset",
    "DatasetError",
    # students
    "SharedPWNet",
    "PWNet",
    "PWNetStar",
    "BCMLP",
    "StudentPolicy",
    "SpecMismatchError",
    "select_pwnet_prototypes",
    # objective and training
    "PrototypeDistillationLoss",
    "DistillConfig",
    "GumbelSchedule",
    "PushSchedule",
    "Distiller",
    "OnlineConfig",
    "OnlineDistiller",
    "PoolSizeSearch",
    "SizeSearchConfig",
    "NonFiniteLossError",
    "CheckpointError",
    # evaluation and explanations
    "evaluate",
    "explain_decisions",
    "interpretability_metrics",
    "write_report",
    "keys",
    # the base of the errors a user can fix
    "ProtopoolError",
]
