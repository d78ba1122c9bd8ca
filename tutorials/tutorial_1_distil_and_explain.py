"""
Distil the bundled teacher and read its explanations
====================================================

The whole pipeline on the bundled LunarLander-v3 PPO teacher: collect a dataset of teacher
episodes, distil it into a Shared-PW-Net, evaluate the student against its teacher, then ask
the student *why* it acts: which prototypes drove each decision, and which real training
states those prototypes are.

This page runs with small settings (8 teacher episodes, 20 epochs, 5 evaluation
episodes): one to two minutes on 2 CPU cores, most of it rendering the stored frames. The
full settings, those of ``protopool demo`` and of the benchmarks, are 30 teacher episodes,
``DistillConfig()`` (100 epochs, the last 20 with prototypes frozen) and 30 evaluation
episodes: a few minutes.
"""

# %%
# A teacher and its dataset
# -------------------------
#
# :func:`~torchrl_protopool.wrap_teacher` splits a TorchRL actor into a frozen *encoder*
# (everything before its head) and the actor itself; the student will read the encoder's
# latent. :func:`~torchrl_protopool.collect_teacher_dataset` runs the teacher in a TorchRL
# collector and stores its complete episodes on disk. ``frame_size`` also keeps a small
# rendered frame per state, so that the explanations can *show* the prototypes' states.
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from torchrl_protopool import (
    DistillConfig,
    Distiller,
    SharedPWNet,
    collect_teacher_dataset,
    evaluate,
    explain_decisions,
    interpretability_metrics,
    make_env,
    wrap_teacher,
)
from torchrl_protopool.explain import (
    ACTION_NAMES,
    plot_assignment,
    plot_gallery,
    plot_timeline,
)
from torchrl_protopool.teachers import load_demo_teacher

torch.set_num_threads(1)  # the networks are tiny: one thread is fastest
out = Path(tempfile.mkdtemp(prefix="protopool-tutorial-"))  # any folder, e.g. "runs"
env = make_env("LunarLander-v3", from_pixels=True)  # renders the frames to store
teacher = wrap_teacher(load_demo_teacher(env), env=env)
print(f"{teacher.latent_dim}-d latent, {teacher.num_actions} actions")
print(teacher.encoder)

data = collect_teacher_dataset(
    env,
    teacher,
    episodes=8,
    path=out / "data",
    frame_size=(80, 120),
    progress=False,
)
print(f"{len(data)} states from {data.meta['episodes']} episodes")
print(data.all_rows)

# %%
# Distil
# ------
#
# Shared-PW-Net with 8 prototypes shared by the 4 actions, 2 slots per action. The
# :class:`~torchrl_protopool.Distiller` initialises the prototypes by k-means on the teacher's
# latents, anneals the Gumbel-softmax slot assignment, pushes the prototypes onto their
# nearest real training states during training, and trains the assignment and ``W`` alone
# in the last ``freeze_last`` epochs. It checkpoints every epoch in ``out_dir``: calling
# :meth:`~torchrl_protopool.Distiller.fit` again resumes.
student = SharedPWNet(teacher, num_prototypes=8, num_slots=2)
config = DistillConfig(epochs=20, freeze_last=5)
distiller = Distiller(student, data, config, out_dir=out / "student", progress=False)
history = distiller.fit()
first, last = history[0]["loss"], history[-1]["loss"]
print(f"{len(history)} epochs, loss {first:.3f} -> {last:.3f}")

# %%
# Evaluate
# --------
#
# Teacher and student play the same episodes (same seeds, same start states).
# ``fidelity`` is the agreement with the teacher's action on the student's own states
# (``accuracy``) and on the teacher's dataset (``dataset_accuracy``).
from torchrl_protopool.evaluation import format_table  # noqa: E402

results = evaluate(
    lambda: make_env("LunarLander-v3"),
    {"teacher": teacher.actor, "student": student},
    episodes=5,
    teacher=teacher,
    dataset=data,
    progress=False,
)
print(format_table(results))  # return ± SE, ratio to the teacher, fidelity

# %%
# Explain decisions
# -----------------
#
# :func:`~torchrl_protopool.explain_decisions` takes any tensordict of states, here a
# rollout of the student, and returns a TensorDict of attributions: per state, the
# contribution of every slot and prototype to every output, the decision and the prototypes
# behind it; per prototype, the real training state it was pushed onto.
student.eval()
rollout = make_env("LunarLander-v3").rollout(300, student)
expl = explain_decisions(student, rollout, data)
print(expl)
names = ACTION_NAMES["demo"]
for t in range(3):
    a = int(expl["states", "decision"][t])
    protos = expl["states", "decision_prototypes"][t].tolist()
    print(f"step {t}: {names[a]!r}, because the state resembles prototypes {protos}")
episodes, steps = expl["prototypes", "episode"], expl["prototypes", "step"]
for m in range(student.head.num_prototypes):
    print(f"prototype {m} is step {steps[m]} of teacher episode {episodes[m]}")


# %%
# The figures
# -----------
#
# The ``plot_*`` functions write a PNG and an SVG and return the data they drew. The
# assignment matrix shows which prototype fills each action's slots (a prototype held by
# two actions is *shared*).
def show(png: Path) -> None:
    """Display a PNG written by a ``plot_*`` function, pixel for pixel."""
    image = plt.imread(png)
    height, width = image.shape[:2]
    plt.figure(figsize=(width / 100, height / 100), dpi=100)
    plt.axes((0, 0, 1, 1))
    plt.imshow(image)
    plt.axis("off")


plot_assignment(student, out / "assignment", names)
show(out / "assignment.png")

# %%
# The gallery shows each prototype's real state: the frame stored with it at collection
# time, its episode and step, and the actions that hold it.
plot_gallery(expl, out / "gallery", names)
show(out / "gallery.png")

# %%
# The timeline shows, step by step, which prototype drove the decision, coloured by the
# action taken.
plot_timeline(expl, out / "timeline", names)
show(out / "timeline.png")

# %%
# Interpretability metrics
# ------------------------
#
# Measured on the teacher's dataset: how often each prototype decides (``usage``), which
# never do (``dead``), how many actions hold each (``sharing``), how certain the slots are
# (``sharpness``), and whether a prototype's nearest states take its actions (``purity``).
metrics = interpretability_metrics(student, data, purity_k=10)
for key in ("usage", "dead", "sharing", "sharpness", "purity"):
    print(f"{key}: {metrics[key]}")

# %%
# The report
# ----------
#
# :func:`~torchrl_protopool.write_report` puts all of it in one static HTML page (assignment,
# gallery, metrics, an explained episode and its GIF): what ``protopool explain RUN_DIR``
# writes.
from torchrl_protopool import write_report  # noqa: E402

page = write_report(
    out / "report",
    student,
    data,
    lambda **kw: make_env("LunarLander-v3", **kw),
    action_names=names,
)
print(sorted(p.name for p in page.parent.iterdir()))
