"""
Continuous control: LunarLanderContinuous-v3
============================================

A continuous teacher (two engines, each throttle in [-1, 1]) distilled into a Shared-PW-Net:
the student regresses the teacher's action (MSE), each output through its own ``tanh``, and
fidelity is measured as the squared error to the teacher's action.

**The teacher.** With the published TD3 agent's weights (``lunarlander-td3``: set
``PROTOPOOL_TEACHERS_DIR`` to the folder holding them, see :doc:`/install`) this page uses
it. Without them it makes a small TorchRL ``Actor`` of its own: an MLP fitted in a few
seconds to the heuristic pilot that ships with gymnasium's LunarLander, a good lander
(about 280 per episode).

**The student's size.** The paper's grid on the TD3 teacher (see :doc:`/guide/benchmarks`,
Table 2) found one slot per action dimension too few (a ``tanh`` output must be driven both
ways) and every pool of four or more prototypes within a few percent of the teacher (30
episodes, 100 epochs; its returns are on that page). With this page's small settings
(20 teacher episodes, 60 epochs, 8 evaluation episodes; about a minute on 2 CPU cores) a
larger pool, P8-S3, is steadier. The full settings are ``episodes=30``,
``DistillConfig()`` (100 epochs) and 30 evaluation episodes per seed.
"""

# %%
# The teacher
# -----------
import tempfile
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from torch import nn
from torchrl.modules import Actor

from torchrl_protopool import (
    DistillConfig,
    Distiller,
    SharedPWNet,
    collect_teacher_dataset,
    evaluate,
    explain_decisions,
    load_named_teacher,
    make_env,
    wrap_teacher,
)
from torchrl_protopool.explain import ACTION_NAMES, plot_assignment
from torchrl_protopool.teachers import default_weights

torch.set_num_threads(1)  # the networks are tiny: one thread is fastest
torch.manual_seed(0)
out = Path(tempfile.mkdtemp(prefix="protopool-tutorial-"))


class HeuristicPilot(nn.Module):
    """gymnasium's ``lunar_lander.heuristic`` for the continuous lander, in torch."""

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        x, y, vx, vy, angle, vangle, left_leg, right_leg = s.unbind(-1)
        angle_target = (0.5 * x + vx).clamp(-0.4, 0.4)  # lean towards the pad
        angle_todo = 0.5 * (angle_target - angle) - vangle
        hover_todo = 0.5 * (0.55 * x.abs() - y) - 0.5 * vy
        landed = (left_leg > 0) | (right_leg > 0)
        angle_todo = torch.where(landed, torch.zeros_like(angle_todo), angle_todo)
        hover_todo = torch.where(landed, -0.5 * vy, hover_todo)
        return torch.stack([20 * hover_todo - 1, -20 * angle_todo], -1).clamp(-1, 1)


def small_actor(env) -> Actor:
    """A 8-64-64-2 MLP ``Actor`` fitted to the heuristic pilot on its own states."""
    pilot = Actor(HeuristicPilot(), in_keys=["observation"], spec=env.action_spec)
    pilot = wrap_teacher(pilot, "identity", env=env)  # it has no encoder
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchRL notes that the pilot has no weights
        demos = collect_teacher_dataset(env, pilot, episodes=10, progress=False)
    obs = demos.all_rows["observation"].clone()
    target = demos.all_rows["teacher", "action"].clone()
    net = nn.Sequential(
        nn.Linear(8, 64),
        nn.Tanh(),
        nn.Linear(64, 64),
        nn.Tanh(),
        nn.Linear(64, 2),
        nn.Tanh(),
    )
    optim = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(2000):
        batch = torch.randint(len(obs), (256,))
        loss = (net(obs[batch]) - target[batch]).pow(2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    return Actor(net, in_keys=["observation"], spec=env.action_spec)


weights = default_weights("lunarlander-td3")  # None without PROTOPOOL_TEACHERS_DIR
if weights is not None and weights.is_file():
    teacher, env_factory = load_named_teacher("lunarlander-td3")
    print("teacher: the published TD3 agent (lunarlander-td3)")
else:
    env_factory = lambda: make_env("LunarLanderContinuous-v3")  # noqa: E731
    teacher = wrap_teacher(small_actor(env_factory()), env=env_factory())
    print("teacher: a small MLP Actor fitted to gymnasium's heuristic pilot")
env = env_factory()
print(f"{teacher.latent_dim}-d latent, {teacher.num_actions} action dimensions")

# %%
# Its dataset, a student, training
# --------------------------------
#
# ``activations`` default to ``tanh`` on dimensions bounded by [-1, 1]; the loss sees the
# output before it is clamped to the spec, so a dimension that overshoots still learns.
data = collect_teacher_dataset(env, teacher, 20, path=out / "data", progress=False)
student = SharedPWNet(teacher, num_prototypes=8, num_slots=3)
config = DistillConfig(epochs=60, freeze_last=10)
distiller = Distiller(student, data, config, out_dir=out / "student", progress=False)
history = distiller.fit()
first, last = history[0]["loss_distill"], history[-1]["loss_distill"]
print(f"{len(data)} states; distillation loss (MSE) {first:.4f} -> {last:.4f}")

# %%
# Evaluation
# ----------
#
# ``mse`` is on the student's own states, ``dataset_mse`` on the teacher's. The first is
# the larger: once the student's small errors take it off the teacher's states, it meets
# states the dataset never showed it, and errors compound. Online distillation
# (:class:`~torchrl_protopool.OnlineDistiller`, ``protopool distill --online ROUNDS``) labels
# the states the student visits itself; the benchmarks compare both.
from torchrl_protopool.evaluation import format_table  # noqa: E402

results = evaluate(
    env_factory,
    {"teacher": teacher.actor, "student": student},
    episodes=8,
    teacher=teacher,
    dataset=data,
    progress=False,
)
print(format_table(results))  # return ± SE, ratio to the teacher, fidelity

# %%
# Explanations of a continuous decision
# -------------------------------------
#
# A continuous student's "decision" is the action dimension with the largest output
# magnitude; each output is the sum of its slots' contributions, so the prototypes that
# drive it can be read off as for a discrete student.
student.eval()
with torch.no_grad():
    rollout = env_factory().rollout(200, student)
expl = explain_decisions(student, rollout, data)
names = ACTION_NAMES["lunarlander-td3"]
for t in (0, 50, 100):
    if t < rollout.shape[0]:
        output = [round(v, 2) for v in expl["states", "output"][t].tolist()]
        top = expl["states", "top_prototypes"][t].tolist()
        top = dict(zip(names, top, strict=True))
        print(f"step {t}: outputs {output}, top prototypes per dimension {top}")

plot_assignment(student, out / "assignment", names)
image = plt.imread(out / "assignment.png")
plt.figure(figsize=(image.shape[1] / 100, image.shape[0] / 100), dpi=100)
plt.axes((0, 0, 1, 1))
plt.imshow(image)
plt.axis("off")
