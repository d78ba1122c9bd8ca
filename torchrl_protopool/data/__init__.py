"""Teacher datasets: replay buffers on disk, their collection, and state selections."""

from torchrl_protopool.data.collect import collect_teacher_dataset
from torchrl_protopool.data.states import action_groups, episode_split, select_pwnet_prototypes
from torchrl_protopool.data.teacher_dataset import (
    IN_MEMORY_BYTES,
    DatasetError,
    InMemoryRows,
    RowReader,
    TeacherDataset,
    new_buffer,
)

__all__ = [
    "IN_MEMORY_BYTES",
    "DatasetError",
    "InMemoryRows",
    "RowReader",
    "TeacherDataset",
    "action_groups",
    "collect_teacher_dataset",
    "episode_split",
    "new_buffer",
    "select_pwnet_prototypes",
]
