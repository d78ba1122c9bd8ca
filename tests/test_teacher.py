"""wrap_teacher on the actor types TorchRL users have."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, OneHot
from torchrl.modules import MLP, Actor, QValueActor

from torchrl_protopool import TeacherSplitError, wrap_teacher


def _obs(n=5, d=8):
    return TensorDict({"observation": torch.randn(n, d)}, [n])


def test_probabilistic_actor_splits_before_head(teacher):
    seq = teacher.actor.module[0].module  # the actor's nn.Sequential
    td = teacher.encoder(_obs())
    expected = seq[:4](td["observation"])
    assert teacher.latent_dim == 64 and teacher.num_actions == 4 and teacher.discrete
    torch.testing.assert_close(td["latent"], expected)
    assert teacher.logits_key == "logits"
    assert all(not p.requires_grad for p in teacher.encoder.parameters())


def test_actor_sequential_keeps_trailing_activation_with_head():
    # TD3-like: Linear → ReLU → Linear → ReLU → Linear → Tanh; the latent is the 300-d ReLU output
    net = nn.Sequential(nn.Linear(8, 40), nn.ReLU(), nn.Linear(40, 30), nn.ReLU(), nn.Linear(30, 2), nn.Tanh())
    spec = Bounded(-1.0, 1.0, (2,))
    teacher = wrap_teacher(Actor(net, spec=spec))
    assert teacher.latent_dim == 30 and not teacher.discrete and teacher.num_actions == 2
    obs = _obs()
    torch.testing.assert_close(teacher.encoder(obs)["latent"], net[:4](obs["observation"]))


def test_qvalue_actor_and_sequence_split():
    spec = OneHot(3)
    qnet = MLP(in_features=8, out_features=3, num_cells=[16, 12])
    teacher = wrap_teacher(QValueActor(qnet, in_keys=["observation"], spec=spec))
    assert teacher.latent_dim == 12 and teacher.logits_key == "action_value"

    body = TensorDictModule(nn.Sequential(nn.Linear(8, 10), nn.ReLU()), ["observation"], ["hidden"])
    head = TensorDictModule(nn.Linear(10, 3), ["hidden"], ["action"])
    seq_teacher = wrap_teacher(TensorDictSequential(body, head), action_spec=spec)
    out = seq_teacher.encoder(_obs())
    assert seq_teacher.latent_dim == 10
    torch.testing.assert_close(out["latent"], out["hidden"])


def test_explicit_and_identity_encoders():
    net = nn.Linear(8, 3)
    actor = Actor(net, spec=Bounded(-1.0, 1.0, (3,)))
    with pytest.raises(TeacherSplitError, match="encoder='identity'"):
        wrap_teacher(actor)
    ident = wrap_teacher(actor, encoder="identity", latent_dim=8)
    obs = _obs()
    torch.testing.assert_close(ident.encoder(obs)["latent"], obs["observation"])
    given = wrap_teacher(actor, encoder=nn.Sequential(nn.Linear(8, 6), nn.ReLU()), latent_dim=6)
    assert given.encoder(obs)["latent"].shape == (5, 6)
    with pytest.raises(TeacherSplitError, match="latent_key"):
        wrap_teacher(actor, encoder=TensorDictModule(nn.Identity(), ["observation"], ["z"]), latent_dim=8)


def test_missing_spec_is_explained():
    body = TensorDictModule(nn.Sequential(nn.Linear(8, 10), nn.ReLU(), nn.Linear(10, 2)), ["observation"], ["action"])
    with pytest.raises(ValueError, match="action_spec"):
        wrap_teacher(body)


def test_actions_outside_the_env_spec_are_refused_with_the_fix():
    """An integer-action actor on a one-hot env plays garbage without an error in TorchRL."""
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.modules import ProbabilisticActor

    from torchrl_protopool import SpecMismatchError, TeacherSplitError, make_env, wrap_teacher

    env = make_env("CartPole-v1")
    net = TensorDictModule(nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 2)), ["observation"], ["logits"])
    categorical = ProbabilisticActor(net, in_keys=["logits"], distribution_class=torch.distributions.Categorical)
    with pytest.raises(SpecMismatchError, match="OneHotCategorical"):
        wrap_teacher(categorical, env=env)
    with pytest.raises(TeacherSplitError, match="TensorDictModule"):
        wrap_teacher(nn.Linear(4, 2), env=env)
    with pytest.raises(TeacherSplitError, match="got a function"):
        wrap_teacher(lambda td: td, env=env)


class _QNet(nn.Module):
    """A hand-written Q-network holding its nn.Sequential (the shape of SB3's QNetwork)."""

    def __init__(self, scale: float = 1.0) -> None:
        super().__init__()
        self.q_net = nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 12), nn.ReLU(), nn.Linear(12, 3))
        self.scale = scale

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q_net(obs * self.scale)


def test_a_custom_q_network_is_split_inside_and_checked():
    spec = OneHot(3)
    teacher = wrap_teacher(QValueActor(_QNet(), in_keys=["observation"], spec=spec))
    obs = _obs()
    assert teacher.latent_dim == 12
    torch.testing.assert_close(
        teacher.encoder(obs)["latent"], teacher.actor.module[0].module.q_net[:4](obs["observation"])
    )
    # a forward that does more than its nn.Sequential (it scales the input): split by tracing
    # it, the scaling in the encoder
    scaled = wrap_teacher(QValueActor(_QNet(scale=2.0), in_keys=["observation"], spec=spec))
    torch.testing.assert_close(
        scaled.encoder(obs)["latent"], scaled.actor.module[0].module.q_net[:4](2.0 * obs["observation"])
    )


class _Branching(nn.Module):
    """A forward that branches on the input's values (not traceable) or ends in no linear layer."""

    def __init__(self, branch: bool) -> None:
        super().__init__()
        self.a, self.b, self.branch = nn.Linear(8, 3), nn.Linear(8, 3), branch

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.branch:
            return self.a(obs) if obs.sum() > 0 else self.b(obs)
        return torch.softmax(self.a(obs) + self.b(obs), -1)


@pytest.mark.parametrize("branch", [True, False])
def test_a_custom_module_that_no_split_computes_is_refused_with_the_fix(branch):
    with pytest.raises(TeacherSplitError, match=r"cannot split QValueActor .*pass encoder="):
        wrap_teacher(QValueActor(_Branching(branch), in_keys=["observation"], spec=OneHot(3)))


def test_an_actor_of_several_observation_keys_is_split_collected_and_distilled(tmp_path):
    """A dict observation (two keys, as TorchRL's GymWrapper gives a gymnasium ``Dict`` space)
    read by a custom Q-net of two arguments: split by tracing, collected, distilled, rolled out."""
    import gymnasium as gym
    import numpy as np
    from torchrl.envs import GymWrapper

    from torchrl_protopool import DistillConfig, Distiller, SharedPWNet, collect_teacher_dataset

    class DictCartPole(gym.ObservationWrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            box = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
            self.observation_space = gym.spaces.Dict({"pos": box, "vel": box})

        def observation(self, obs: np.ndarray) -> dict:
            return {"pos": obs[:2].astype(np.float32), "vel": obs[2:].astype(np.float32)}

    class TwoInputs(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body, self.out = nn.Sequential(nn.Linear(4, 16), nn.Tanh()), nn.Linear(16, 2)

        def forward(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
            return self.out(self.body(torch.cat([pos, vel], -1)))

    def make() -> GymWrapper:
        return GymWrapper(DictCartPole(gym.make("CartPole-v1")))

    env = make()
    torch.manual_seed(0)
    actor = QValueActor(TwoInputs(), in_keys=["pos", "vel"], spec=env.action_spec)
    teacher = wrap_teacher(actor, env=env)
    td = env.reset()
    net = actor.module[0].module
    torch.testing.assert_close(teacher.encoder(td)["latent"], net.body(torch.cat([td["pos"], td["vel"]], -1)))
    data = collect_teacher_dataset(make(), teacher, 3, tmp_path / "data", seed=0, progress=False)
    student = SharedPWNet(teacher)
    Distiller(student, data, DistillConfig(epochs=2, freeze_last=1), progress=False, logger=None).fit()
    rollout = make().rollout(20, student)
    assert {"pos", "vel", "action"} <= set(rollout.keys()) and rollout["action"].shape[-1] == 2


def test_a_custom_q_network_splits_on_a_real_env():
    from torchrl_protopool import make_env

    env = make_env("CartPole-v1")

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Linear(32, 2))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.body(x)

    teacher = wrap_teacher(QValueActor(Net(), in_keys=["observation"], spec=env.action_spec), env=env)
    assert teacher.latent_dim == 32 and teacher.discrete


def test_an_actor_that_leaves_the_box_is_distilled_clipped_or_refused():
    """An unbounded Gaussian mean (most PPO code lets the env clip it): by default the
    teacher acts and labels through the clip the env applies, and says so; on request, refused."""
    from torchrl_protopool import SpecMismatchError, keys, make_env

    env = make_env("LunarLanderContinuous-v3")  # a [-1, 1]² box
    net = nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 2))
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.copy_(torch.tensor([3.0, -0.5]))  # the first dimension always outside the box
    actor = Actor(net, spec=env.action_spec)
    with pytest.warns(UserWarning, match="clipped into the box"):
        teacher = wrap_teacher(actor, env=env)
    label = teacher.label(env.reset())[keys.TEACHER_ACTION]
    torch.testing.assert_close(label, torch.tensor([1.0, -0.5]))
    assert teacher.action_clip.clipped == 2 and teacher.action_clip.seen == 4  # the probe, then the label
    assert teacher.actor is actor  # the actor itself is the user's
    with pytest.raises(SpecMismatchError, match="out_of_bounds='clip'"):
        wrap_teacher(actor, env=env, out_of_bounds="error")
    with pytest.raises(ValueError, match="'clip' or 'error'"):
        wrap_teacher(actor, env=env, out_of_bounds="ignore")


def test_an_actor_inside_its_box_is_left_as_it_is(continuous_teacher):
    import warnings

    from torchrl_protopool import make_env

    env = make_env("LunarLanderContinuous-v3")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to say
        teacher = wrap_teacher(continuous_teacher.actor, env=env)
    assert teacher.action_clip is not None and teacher.action_clip.clipped == 0


def test_action_spaces_and_memories_a_student_cannot_hold_are_refused_with_the_fix():
    from torchrl.data import Binary, MultiOneHot
    from torchrl.modules import LSTMModule

    from torchrl_protopool import SpecMismatchError

    net = nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 4))
    for spec in (MultiOneHot([2, 2]), Binary(4)):
        with pytest.raises(SpecMismatchError, match="Flatten the choices"):
            wrap_teacher(TensorDictModule(net, ["observation"], ["action"]), action_spec=spec, latent_dim=16)
    lstm = LSTMModule(input_size=8, hidden_size=16, in_key="observation", out_key="embed")
    head = TensorDictModule(nn.Linear(16, 2), ["embed"], ["action"])
    with pytest.raises(TeacherSplitError, match="recurrent"):
        wrap_teacher(TensorDictSequential(lstm, head), action_spec=Bounded(-1.0, 1.0, (2,)))
