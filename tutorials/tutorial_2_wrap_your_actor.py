"""
Wrap your own actor
===================

Any TorchRL actor can be a teacher. :func:`~torchrl_protopool.wrap_teacher` needs to know
where the actor's *encoder* ends: the student keeps the encoder (frozen) and replaces what
follows, the head, by its prototype layer. It finds the split itself for the usual TorchRL
actors (``Actor``, ``ProbabilisticActor``, ``QValueActor``, a ``TensorDictSequential``),
takes an encoder you give it, and says what to do when it cannot split.

The actors below are freshly initialised stand-ins for your trained ones: this page is
about the wrapping, and runs in seconds. Tutorial 1 trains a student on a real teacher.
"""

# %%
# A ``ProbabilisticActor`` (a policy-gradient agent's actor)
# ----------------------------------------------------------
#
# A network writing logits, followed by a distribution. The split drops the distribution
# and cuts the network before its last layer with parameters: the encoder is the MLP's
# body, and its output (here 64-d) is the latent the student reads.
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import (
    MLP,
    Actor,
    OneHotCategorical,
    ProbabilisticActor,
    QValueActor,
)

from torchrl_protopool import SharedPWNet, TeacherSplitError, make_env, wrap_teacher

torch.manual_seed(0)
env = make_env("LunarLander-v3")  # 8-d observation, 4 discrete actions (one-hot)
obs_dim = env.observation_spec["observation"].shape[-1]
n_actions = env.action_spec.space.n

logits_net = TensorDictModule(
    nn.Sequential(
        nn.Linear(obs_dim, 64),
        nn.Tanh(),
        nn.Linear(64, 64),
        nn.Tanh(),
        nn.Linear(64, n_actions),
    ),
    in_keys=["observation"],
    out_keys=["logits"],
)
ppo_actor = ProbabilisticActor(
    logits_net,
    in_keys=["logits"],
    spec=env.action_spec,
    distribution_class=OneHotCategorical,
)
teacher = wrap_teacher(ppo_actor, env=env)
print(teacher.encoder)
print(f"{teacher.latent_dim}-d latent, {teacher.num_actions} actions")
print(f"the teacher's logits are at {teacher.logits_key!r}")

# %%
# The student is a TorchRL policy: ``env.rollout`` runs it as it is. It writes the action
# in the env's own encoding (one-hot here) and its reasoning under ``"protopool"``.
student = SharedPWNet(teacher, num_prototypes=8, num_slots=2)
rollout = env.rollout(3, student)
print(rollout["action"])
print(rollout["protopool"])

# %%
# A ``QValueActor`` (a DQN agent)
# -------------------------------
#
# The Q-network's last layer is the head; the ``QValueModule`` that picks the argmax is
# dropped for the split, and the Q-values become the teacher's logits (what
# ``DistillConfig(distill="kl")`` distils).
q_net = MLP(in_features=obs_dim, out_features=n_actions, num_cells=[128, 128])
q_actor = QValueActor(q_net, spec=env.action_spec)
teacher = wrap_teacher(q_actor, env=env)
print(f"{teacher.latent_dim}-d latent, the Q-values are at {teacher.logits_key!r}")

# %%
# An ``Actor`` (a deterministic continuous agent: DDPG, TD3)
# ----------------------------------------------------------
#
# Trailing layers without parameters (the ``Tanh`` squashing the action) go with the
# head; the student has a ``tanh`` output of its own on action dimensions bounded by
# [-1, 1].
cenv = make_env("LunarLanderContinuous-v3")  # 2 actions in [-1, 1]
td3_actor = Actor(
    nn.Sequential(
        nn.Linear(obs_dim, 256),
        nn.ReLU(),
        nn.Linear(256, 256),
        nn.ReLU(),
        nn.Linear(256, 2),
        nn.Tanh(),
    ),
    in_keys=["observation"],
    spec=cenv.action_spec,
)
teacher = wrap_teacher(td3_actor, env=cenv)
student = SharedPWNet(teacher, num_prototypes=4, num_slots=3)
print(f"{teacher.latent_dim}-d latent, {teacher.num_actions} action dimensions")
with torch.no_grad():
    print(cenv.rollout(3, student)["action"])

# %%
# A custom encoder
# ----------------
#
# An actor built as a ``TensorDictSequential`` of modules is split before its last
# module, and the latent is whatever that module reads (here ``"features"``, copied to
# ``"latent"``).
encoder = TensorDictModule(
    nn.Sequential(nn.Linear(obs_dim, 32), nn.ReLU()),
    in_keys=["observation"],
    out_keys=["features"],
)
head = TensorDictModule(
    nn.Linear(32, n_actions),
    in_keys=["features"],
    out_keys=["logits"],
)
seq_actor = ProbabilisticActor(
    TensorDictSequential(encoder, head),
    in_keys=["logits"],
    spec=env.action_spec,
    distribution_class=OneHotCategorical,
)
print(f"{wrap_teacher(seq_actor, env=env).latent_dim}-d latent")

# %%
# Or say where the encoder is: a ``TensorDictModule`` writing the latent key, or a plain
# ``nn.Module`` applied to the actor's ``in_keys``. ``encoder="identity"`` distils from
# the observation itself.
first_layer = logits_net.module[:2]
print(f"{wrap_teacher(ppo_actor, encoder=first_layer, env=env).latent_dim}-d latent")
print(f"{wrap_teacher(ppo_actor, encoder='identity', env=env).latent_dim}-d latent")


# %%
# When it cannot be split
# -----------------------
#
# A network written as one ``nn.Module`` class has no visible layer boundary. Wrapping it
# raises :class:`~torchrl_protopool.TeacherSplitError`, whose message names the options:
class Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh())
        self.head = nn.Linear(64, n_actions)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(observation))


net = Net()
opaque = ProbabilisticActor(
    TensorDictModule(net, in_keys=["observation"], out_keys=["logits"]),
    in_keys=["logits"],
    spec=env.action_spec,
    distribution_class=OneHotCategorical,
)
try:
    wrap_teacher(opaque, env=env)
except TeacherSplitError as err:
    print(f"TeacherSplitError: {err}")

# %%
# The fix is to pass the part that is the encoder:
teacher = wrap_teacher(opaque, encoder=net.body, env=env)
print(f"{teacher.latent_dim}-d latent")

# %%
# The teacher's labels
# --------------------
#
# :meth:`Teacher.label <torchrl_protopool.Teacher.label>` writes what the student learns
# from: the teacher's deterministic action and logits, and the latent. The keys are
# defaults in :mod:`torchrl_protopool.keys`: ``wrap_teacher(..., teacher_action_key=k)``
# renames the label, and ``PrototypeDistillationLoss(...).set_keys(teacher_action=k)``
# reads it under that name.
labelled = teacher.label(env.rollout(4, teacher.actor))
print(labelled.select("latent", ("teacher", "action"), ("teacher", "logits")))
