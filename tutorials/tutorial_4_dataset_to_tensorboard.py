"""
From a dataset on disk to a TensorBoard log
===========================================

Collection and training are separate steps: a teacher dataset is a folder on disk (a TorchRL
replay buffer, ``LazyMemmapStorage``, memory-mapped when loaded, never read into memory
whole), which any number of students can be trained on later. This page collects one,
reloads it as a later session would, trains a student that logs to TensorBoard, resumes the
run for more epochs, and reads the log back.

TensorBoard is an optional dependency: ``pip install -e ".[tensorboard]"`` (the ``docs`` extra
includes it). Small settings: 6 teacher episodes and 12 + 4 epochs, under a minute on 2 CPU
cores; the full settings are 30 episodes and ``DistillConfig()`` (100 epochs).

The same steps on the command line:

.. code-block:: bash

    protopool collect --episodes 30 --out runs/collect
    protopool distill --data runs/collect/data --logger tensorboard --out runs/distill
    tensorboard --logdir runs/distill/logs
"""

# %%
# Collect once
# ------------
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchrl_protopool import (
    DistillConfig,
    Distiller,
    SharedPWNet,
    TeacherDataset,
    collect_teacher_dataset,
    make_env,
    wrap_teacher,
)
from torchrl_protopool.teachers import load_demo_teacher

torch.set_num_threads(1)  # the networks are tiny: one thread is fastest
root = Path(tempfile.mkdtemp(prefix="protopool-tutorial-"))  # e.g. "runs"

env = make_env("LunarLander-v3")
teacher = wrap_teacher(load_demo_teacher(env), env=env)
collect_teacher_dataset(env, teacher, episodes=6, path=root / "data", progress=False)
print(sorted(p.name for p in (root / "data").iterdir()))

# %%
# Load it later
# -------------
#
# :meth:`TeacherDataset.load <torchrl_protopool.TeacherDataset.load>` checks the folder
# (``meta.json``, every file's size, no NaN) and maps it; nothing in it is unpickled.
# ``meta`` records how it was collected, the keys it was written with, and the teacher's
# returns.
data = TeacherDataset.load(root / "data")
print(f"{len(data)} states of {data.meta['latent_dim']}-d latents")
print({k: data.meta[k] for k in ("episodes", "exploration_type", "epsilon")})

# %%
# Train with a TensorBoard logger
# -------------------------------
#
# ``logger="tensorboard"`` is TorchRL's ``TensorboardLogger``, writing under
# ``out_dir/logs``; any ``torchrl.record.loggers.Logger`` can be passed instead (CSV, W&B,
# MLflow). The loss terms, the Gumbel schedule and the fidelity on the held-out episodes are
# logged once per epoch.
student = SharedPWNet(teacher, num_prototypes=8, num_slots=2)
run = root / "student"
config = DistillConfig(epochs=12, freeze_last=3)
first = Distiller(
    student,
    data,
    config,
    out_dir=run,
    logger="tensorboard",
    progress=False,
)
first.fit()
first.logger.experiment.flush()  # TensorBoard writes in the background: flush it
print(sorted(p.name for p in run.iterdir()))

# %%
# Resume for more epochs
# ----------------------
#
# The run checkpoints after every epoch; the same call resumes where it stopped. A larger
# ``epochs`` continues the same run (the only setting a resume may change): here 4 more.
resumed = Distiller(
    SharedPWNet(teacher, num_prototypes=8, num_slots=2),
    data,
    DistillConfig(epochs=16, freeze_last=3),
    out_dir=run,
    logger="tensorboard",
    progress=False,
)
history = resumed.fit()
resumed.logger.experiment.flush()
print(f"{len(history)} epochs in the history; the student is in {run / 'student.pt'}")
student = SharedPWNet.load(run / "student.pt", teacher)

# %%
# Read the log
# ------------
#
# ``tensorboard --logdir`` on the folder shows these curves; here they are read back with
# TensorBoard's own reader.
events = EventAccumulator(str(run / "logs" / "distill")).Reload()
tags = sorted(events.Tags()["scalars"])
print(tags)
print("epochs logged:", [p.step for p in events.Scalars("distill/loss")])
shown = ["loss", "loss_distill", "val_accuracy", "gumbel_scale"]
fig, axes = plt.subplots(1, len(shown), figsize=(12, 2.6), squeeze=False)
for ax, tag in zip(axes[0], shown, strict=True):
    points = events.Scalars(f"distill/{tag}")
    ax.plot([p.step for p in points], [p.value for p in points], marker=".")
    ax.set_title(tag, fontsize=9)
    ax.set_xlabel("epoch")
fig.tight_layout()
