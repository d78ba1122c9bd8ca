"""torchrl-protopool: distil any TorchRL actor into a self-interpretable prototype policy.

The pieces, in the order a run uses them: :func:`wrap_teacher` (a TorchRL actor and its
frozen encoder), :func:`collect_teacher_dataset` (a replay buffer on disk),
:class:`SharedPWNet` (the student policy), :class:`PrototypeDistillationLoss` (its
objective), :class:`Distiller` (the training loop), :func:`evaluate` (student vs teacher).
"""

from torchrl_protopool.checkpoint import CheckpointError
from torchrl_protopool.data import DatasetError, RowReader, TeacherDataset, collect_teacher_dataset
from torchrl_protopool.envs import make_env
from torchrl_protopool.evaluation import EpsilonRandomAction, dataset_fidelity, evaluate, mean_se, run_episodes
from torchrl_protopool.explain import explain, interpretability_metrics, write_report
from torchrl_protopool.modules import (
    BCMLP,
    PROTOPOOL_KEY,
    PrototypeHead,
    PWNet,
    PWNetStar,
    SharedPWNet,
    SpecMismatchError,
    StudentPolicy,
    Teacher,
    TeacherSplitError,
    default_projection,
    select_pwnet_prototypes,
    wrap_teacher,
)
from torchrl_protopool.objectives import PrototypeDistillationLoss, slot_orthogonality
from torchrl_protopool.training import (
    DistillConfig,
    Distiller,
    GumbelSchedule,
    NonFiniteLossError,
    ProjectionSchedule,
    init_prototypes,
    project_prototypes,
)

__version__ = "0.1.0"

__all__ = [
    "BCMLP",
    "PROTOPOOL_KEY",
    "CheckpointError",
    "DatasetError",
    "DistillConfig",
    "Distiller",
    "EpsilonRandomAction",
    "GumbelSchedule",
    "NonFiniteLossError",
    "PWNet",
    "PWNetStar",
    "ProjectionSchedule",
    "PrototypeDistillationLoss",
    "PrototypeHead",
    "RowReader",
    "SharedPWNet",
    "SpecMismatchError",
    "StudentPolicy",
    "Teacher",
    "TeacherDataset",
    "TeacherSplitError",
    "collect_teacher_dataset",
    "dataset_fidelity",
    "default_projection",
    "evaluate",
    "explain",
    "init_prototypes",
    "interpretability_metrics",
    "make_env",
    "mean_se",
    "project_prototypes",
    "run_episodes",
    "select_pwnet_prototypes",
    "slot_orthogonality",
    "wrap_teacher",
    "write_report",
]
