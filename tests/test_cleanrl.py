"""CleanRL checkpoints as teachers: CleanRL-shaped agents built here (the attribute names of
CleanRL's single-file scripts, random weights), saved as CleanRL saves them, loaded back with
from_cleanrl, labelling as the agent's own greedy / deterministic action."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from torchrl_protopool import SharedPWNet, SpecMismatchError, keys, make_env
from torchrl_protopool.teachers import from_cleanrl
from torchrl_protopool.teachers.cleanrl import CleanRLCheckpointError


class QNetwork(nn.Module):
    """dqn.py's Q-network."""

    def __init__(self, obs: int, actions: int, hidden: tuple[int, int] = (120, 84)) -> None:
        super().__init__()
        h1, h2 = hidden
        self.network = nn.Sequential(
            nn.Linear(obs, h1), nn.ReLU(), nn.Linear(h1, h2), nn.ReLU(), nn.Linear(h2, actions)
        )

    def latent(self, x: torch.Tensor) -> torch.Tensor:
        return self.network[:-1](x)

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x).argmax(-1)


def _tanh_mlp(obs: int, out: int, hidden: int = 64) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(obs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, out)
    )


class PPOAgent(nn.Module):
    """ppo.py's discrete agent: a critic and an actor of logits."""

    def __init__(self, obs: int, actions: int) -> None:
        super().__init__()
        self.critic, self.actor = _tanh_mlp(obs, 1), _tanh_mlp(obs, actions)

    def latent(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor[:-1](x)

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor(x).argmax(-1)


class PPOContinuousAgent(nn.Module):
    """ppo_continuous_action.py's agent: a critic, a Gaussian mean and its log-std."""

    def __init__(self, obs: int, act_dim: int) -> None:
        super().__init__()
        self.critic, self.actor_mean = _tanh_mlp(obs, 1), _tanh_mlp(obs, act_dim)
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def latent(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor_mean[:-1](x)

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor_mean(x)


class _ScaledActor(nn.Module):
    """DDPG / TD3 / SAC's actor body, and the buffers that scale its tanh onto the env's box."""

    def __init__(self, env, hidden: int) -> None:
        super().__init__()
        obs, space = env.observation_spec["observation"].shape[-1], env.action_spec.space
        self.fc1, self.fc2 = nn.Linear(obs, hidden), nn.Linear(hidden, hidden)
        self.register_buffer("action_scale", (space.high - space.low) / 2.0)
        self.register_buffer("action_bias", (space.high + space.low) / 2.0)

    def latent(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.fc2(torch.relu(self.fc1(x))))


class TD3Actor(_ScaledActor):
    """td3_continuous_action.py's (and DDPG's) actor."""

    def __init__(self, env, hidden: int = 256) -> None:
        super().__init__(env, hidden)
        self.fc_mu = nn.Linear(hidden, env.action_spec.shape[-1])

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc_mu(self.latent(x))) * self.action_scale + self.action_bias


class SACActor(_ScaledActor):
    """sac_continuous_action.py's actor: its deterministic action is the squashed mean."""

    def __init__(self, env, hidden: int = 256) -> None:
        super().__init__(env, hidden)
        self.fc_mean = nn.Linear(hidden, env.action_spec.shape[-1])
        self.fc_logstd = nn.Linear(hidden, env.action_spec.shape[-1])

    def act(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc_mean(self.latent(x))) * self.action_scale + self.action_bias


class QCritic(nn.Module):
    """TD3's / SAC's Q-function, saved after the actor in their tuple."""

    def __init__(self, obs: int, act_dim: int, hidden: int = 32) -> None:
        super().__init__()
        self.fc1, self.fc2, self.fc3 = nn.Linear(obs + act_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)


def _saved(family: str, env, path):
    """A seeded CleanRL-shaped agent for ``env``, saved at ``path`` as its script saves it;
    returns the agent and its latent size."""
    torch.manual_seed(0)
    obs, spec = env.observation_spec["observation"].shape[-1], env.action_spec
    if family == "dqn":  # not CleanRL's default 120/84: the sizes are read from the state dict
        agent, latent = QNetwork(obs, spec.space.n, hidden=(32, 24)), 24
    elif family == "ppo":
        agent, latent = PPOAgent(obs, spec.space.n), 64
    elif family == "ppo_continuous":
        agent, latent = PPOContinuousAgent(obs, spec.shape[-1]), 64
    elif family == "td3":
        agent, latent = TD3Actor(env), 256
    else:
        agent, latent = SACActor(env, hidden=48), 48
    if family == "td3":  # the actor first, then the Q-functions
        critics = [QCritic(obs, spec.shape[-1]).state_dict() for _ in range(2)]
        torch.save((agent.state_dict(), *critics), path)
    else:
        torch.save(agent.state_dict(), path)
    return agent, latent


@pytest.mark.parametrize(
    ("family", "env_id"),
    [
        ("dqn", "CartPole-v1"),
        ("ppo", "CartPole-v1"),
        ("ppo_continuous", "Pendulum-v1"),
        ("td3", "Pendulum-v1"),
        ("sac", "Pendulum-v1"),
    ],
)
def test_a_cleanrl_checkpoint_labels_as_the_agent_acts(family, env_id, tmp_path):
    env = make_env(env_id)
    agent, latent = _saved(family, env, tmp_path / f"{family}.cleanrl_model")
    rng = torch.get_rng_state()
    teacher = from_cleanrl(tmp_path / f"{family}.cleanrl_model", env)
    assert torch.equal(rng, torch.get_rng_state())  # loading draws nothing from the caller's stream
    with torch.no_grad():
        obs = env.rollout(32, break_when_any_done=False)["observation"]
        expected, expected_latent = agent.act(obs), agent.latent(obs)
    labelled = teacher.label(env.reset().expand(len(obs)).clone().set("observation", obs))
    action = labelled[keys.TEACHER_ACTION]
    if teacher.discrete:
        assert torch.equal(action.argmax(-1), expected)
        logits = agent.network(obs) if family == "dqn" else agent.actor(obs)
        torch.testing.assert_close(labelled[keys.TEACHER_LOGITS], logits)
    else:  # PPO's mean is unbounded: labelled as the env executes it, clipped into the box
        torch.testing.assert_close(action, expected.clamp(-2.0, 2.0))
    assert teacher.latent_dim == latent
    torch.testing.assert_close(labelled[keys.LATENT], expected_latent)
    student = SharedPWNet(teacher)  # a student builds on it, and acts in the env
    assert env.rollout(5, student)["action"].shape[0] == 5


def test_a_state_dict_in_memory_and_an_explicit_algo(tmp_path):
    env = make_env("Pendulum-v1")
    agent, _ = _saved("td3", env, tmp_path / "td3.cleanrl_model")
    teacher = from_cleanrl(agent.state_dict(), env, algo="ddpg")  # DDPG's actor is TD3's
    obs = env.reset()
    expected = agent.act(obs["observation"]).detach()
    torch.testing.assert_close(teacher.label(obs)[keys.TEACHER_ACTION], expected)


def _one_line(err: pytest.ExceptionInfo) -> str:
    message = str(err.value)
    assert "\n" not in message
    return message


def test_what_from_cleanrl_cannot_load_is_said_in_one_line(tmp_path):
    cartpole = make_env("CartPole-v1")
    with pytest.raises(FileNotFoundError, match=r"torch\.save\(agent\.state_dict\(\)") as err:
        from_cleanrl(tmp_path / "missing.cleanrl_model", cartpole)
    _one_line(err)
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    with pytest.raises(CleanRLCheckpointError, match=r"is not a saved state dict.*state_dict") as err:
        from_cleanrl(tmp_path / "notes.txt", cartpole)
    _one_line(err)
    with pytest.raises(CleanRLCheckpointError, match="no CleanRL agent") as err:
        from_cleanrl({"encoder.weight": torch.zeros(2, 4), "head.weight": torch.zeros(2, 2)}, cartpole)
    message = _one_line(err)
    assert "encoder.weight" in message and "algo=" in message  # what was found, and the fix
    assert all(family in message for family in ("dqn", "ppo", "ppo_continuous", "td3", "ddpg", "sac"))
    q_network = QNetwork(4, 2).state_dict()
    with pytest.raises(CleanRLCheckpointError, match=r"lacks actor\.0\.weight") as err:
        from_cleanrl(q_network, cartpole, algo="ppo")
    _one_line(err)
    with pytest.raises(SpecMismatchError, match=r"reads 5 observation features.*has 4.*trained on") as err:
        from_cleanrl(QNetwork(5, 2).state_dict(), cartpole)
    _one_line(err)
    with pytest.raises(SpecMismatchError, match="has 3 actions, the env has 2") as err:
        from_cleanrl(QNetwork(4, 3).state_dict(), cartpole)
    _one_line(err)
    with pytest.raises(SpecMismatchError, match="discrete actions") as err:
        from_cleanrl(QNetwork(3, 2).state_dict(), make_env("Pendulum-v1"))
    _one_line(err)


def test_the_cli_collects_and_distils_from_a_cleanrl_spec(tmp_path, capsys):
    from torchrl_protopool import TeacherDataset
    from torchrl_protopool.cli import main

    path = tmp_path / "dqn.cleanrl_model"
    _saved("dqn", make_env("CartPole-v1"), path)
    spec = f"cleanrl:CartPole-v1:{path}"
    assert main(["collect", "--teacher", spec, "--episodes", "2", "--out", str(tmp_path / "c")]) == 0
    data = TeacherDataset.load(tmp_path / "c" / "data")
    assert len(data) > 0 and data.meta["episodes"] == 2
    # the next command finds the teacher in the run's run.json, from anywhere
    distill = ["--epochs", "1", "--freeze-last", "0", "--eval-episodes", "0", "--out", str(tmp_path / "d")]
    assert main(["distill", "--data", str(tmp_path / "c"), *distill]) == 0
    capsys.readouterr()
    missing = f"cleanrl:CartPole-v1:{tmp_path / 'missing.cleanrl_model'}"
    assert main(["collect", "--teacher", missing, "--out", str(tmp_path / "m")]) == 1
    assert main(["collect", "--teacher", "cleanrl:nothing", "--out", str(tmp_path / "bad")]) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "cleanrl_model" in err[0] and "cleanrl:ENV_ID:PATH" in err[1]
