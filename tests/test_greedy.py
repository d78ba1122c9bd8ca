"""The greedy form of a discrete actor gives the actor's own deterministic action (ties
included), exists only where it can, and a collection that finds it wrong on its first batch
goes on with the actor itself."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, OneHot
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import MaskedCategorical, OneHotCategorical, ProbabilisticActor, QValueActor, TanhNormal

from torchrl_protopool import collect_teacher_dataset, make_env
from torchrl_protopool.data import vector_envs
from torchrl_protopool.modules.greedy import GreedyActor, greedy_actor


def _logits() -> torch.Tensor:
    """Random logits, and rows with exact ties (two or all four actions equal)."""
    gen = torch.Generator().manual_seed(0)
    ties = torch.tensor([[1.0, 1.0, 0.0, -1.0], [0.5, 0.5, 0.5, 0.5], [-2.0, 3.0, 3.0, 0.0]])
    return torch.cat([torch.randn(500, 4, generator=gen) * 5, ties])


def _actors() -> dict[str, nn.Module]:
    identity = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["logits"])
    spec = OneHot(4)
    return {
        "probabilistic": ProbabilisticActor(
            identity, in_keys=["logits"], distribution_class=OneHotCategorical, spec=spec, return_log_prob=True
        ),
        "q one-hot": QValueActor(nn.Identity(), in_keys=["observation"], spec=spec),
        "q categorical": QValueActor(nn.Identity(), in_keys=["observation"], action_space="categorical"),
    }


@pytest.mark.parametrize("name", list(_actors()))
def test_the_greedy_form_acts_as_the_actor_ties_included(name):
    actor = _actors()[name]
    greedy = greedy_actor(actor)
    assert isinstance(greedy, GreedyActor) and greedy.out_keys == ["action"]
    state = TensorDict({"observation": _logits()}, [503])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        expected, got = actor(state.copy())["action"], greedy(state.copy())["action"]
    assert got.dtype == expected.dtype and torch.equal(got, expected)
    if name != "q categorical":
        assert got[-2].sum() == 4  # a four-way tie marks every action, as the actor does


def test_no_greedy_form_where_the_action_could_differ():
    net = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["logits"])
    masked = ProbabilisticActor(net, in_keys=["logits"], distribution_class=MaskedCategorical)
    safe = ProbabilisticActor(net, in_keys=["logits"], distribution_class=OneHotCategorical, spec=OneHot(4), safe=True)
    params = TensorDictModule(lambda x: (x, x.abs() + 1), in_keys=["observation"], out_keys=["loc", "scale"])
    box = Bounded(-1.0, 1.0, shape=(4,))
    continuous = ProbabilisticActor(params, in_keys=["loc", "scale"], distribution_class=TanhNormal, spec=box)
    for actor in (masked, safe, net, continuous):
        assert greedy_actor(actor) is None


def test_a_greedy_form_that_disagrees_on_the_first_batch_is_dropped(teacher, monkeypatch, tmp_path):
    """A greedy form that always picks action 0 is caught on the first batch: the dataset is
    the one the actor itself collects, byte for byte."""
    wrong = GreedyActor(teacher.actor.module[0], "logits", lambda logits: torch.zeros_like(logits, dtype=torch.long))
    factory = lambda: make_env("LunarLander-v3")  # noqa: E731
    honest = collect_teacher_dataset(factory, teacher, 3, tmp_path / "honest", seed=2, num_envs=3, progress=False)
    built = []
    monkeypatch.setattr(vector_envs, "greedy_actor", lambda policy: built.append(policy) or wrong)
    caught = collect_teacher_dataset(factory, teacher, 3, tmp_path / "caught", seed=2, num_envs=3, progress=False)
    assert built == [teacher.actor] and len(caught) == len(honest) > 0
    for key in honest.all_rows.keys(True, True):
        assert torch.equal(caught.all_rows[key], honest.all_rows[key]), key


@pytest.mark.parametrize("which", ["teacher", "continuous_teacher"])
def test_a_students_plain_action_is_its_action_and_evaluations_use_it(which, request):
    """On plain tensors, the student's deterministic action is the one its forward writes; an
    evaluation's envs then step with it after the first batch checked it (a student whose
    encoder reads two observations has none)."""
    from torchrl_protopool import SharedPWNet
    from torchrl_protopool.data.vector_envs import EpisodeBudget, direct_collector, gym_vector_env

    teacher = request.getfixturevalue(which)
    name = "LunarLander-v3" if which == "teacher" else "LunarLanderContinuous-v3"
    torch.manual_seed(0)
    student = SharedPWNet(teacher, 8, 2).eval()
    states = make_env(name).rollout(40, teacher.actor)
    key, act = student.plain_action()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = student(states.select(key).copy())["action"]
    assert key == "observation" and torch.equal(act(states[key]), expected)
    env = gym_vector_env(make_env(name), 2, EpisodeBudget(4))
    collector = direct_collector(env, student, 5, 2, torch.device("cpu"))
    assert collector.fast is not None and not collector.fast_checked
    list(collector)
    assert collector.fast is not None and collector.fast_checked  # checked, and kept
    collector.shutdown()
    two = TensorDictModule(lambda a, b: a + b, in_keys=["observation", "other"], out_keys=[teacher.latent_key])
    student.module[0] = two
    assert student.plain_action() is None
