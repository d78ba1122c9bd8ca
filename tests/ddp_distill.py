"""Worker of tests/test_distributed.py, run by torchrun: distil a dataset on every rank and
save each rank's head (python -m torch.distributed.run --standalone --nproc_per_node 2 ...)."""

from __future__ import annotations

import sys

import torch

from torchrl_protopool import DistillConfig, Distiller, PushSchedule, SharedPWNet, TeacherDataset, make_env
from torchrl_protopool.distributed import init_from_env, world
from torchrl_protopool.modules.teacher import wrap_teacher
from torchrl_protopool.teachers import load_demo_teacher


def config() -> DistillConfig:
    # no held-out episode: on the 3-episode fixture the split leaves 2 to train on, where one
    # pushed prototype lands on a neighbouring state of the same episode under the
    # all-reduce's rounding (the test compares pushed states exactly)
    push = PushSchedule(start=1, every=1)
    return DistillConfig(epochs=4, freeze_last=1, batch_size=64, push=push, val_fraction=0.0)


def main() -> None:
    torch.set_num_threads(1)
    data, out = sys.argv[1], sys.argv[2]
    assert init_from_env(), "run me with torchrun"
    env = make_env("LunarLander-v3")
    teacher = wrap_teacher(load_demo_teacher(env), env=env)
    student = SharedPWNet(teacher, 6, 2)
    Distiller(student, TeacherDataset.load(data), config(), out_dir=out, logger=None, progress=False).fit(resume=False)
    rank, _ = world()
    torch.save(student.head.state_dict(), f"{out}/rank{rank}.pt")
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
