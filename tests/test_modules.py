"""SharedPWNet: shapes, keys, specs, and use as a TorchRL policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import SharedPWNet, SpecMismatchError, make_env, wrap_teacher
from torchrl_protopool.modules import PrototypeHead
from torchrl_protopool.modules.similarity import log_similarity, pass_through_relu
from torchrl_protopool.teachers import load_demo_teacher


@pytest.mark.parametrize("categorical", [False, True])
def test_discrete_student_keys_and_action_encoding(categorical):
    env = make_env("LunarLander-v3", categorical_action_encoding=categorical)
    teacher = wrap_teacher(load_demo_teacher(env), env=env)
    student = SharedPWNet(teacher, num_prototypes=6, num_slots=3)
    td = student(env.reset())
    assert td["logits"].shape == (4,)
    assert td["protopool", "similarity"].shape == (6,)
    assert td["protopool", "sq_distance"].shape == (6,)
    assert td["protopool", "slot_similarity"].shape == (4, 3)
    assert td["protopool", "assignment"].shape == (4, 6, 3)
    assert env.action_spec.is_in(td["action"])
    assert td["action"].shape == (() if categorical else (4,))
    assert int(td["action"].argmax() if not categorical else td["action"]) == int(td["logits"].argmax())


@pytest.mark.parametrize("categorical", [False, True])
def test_greedy_action_is_the_distributions_mode(categorical):
    """The student's greedy action skips building the distribution: it must be the mode the
    distribution returns (ties and NaN logits included, under DETERMINISTIC, MODE and no
    context)."""
    env = make_env("LunarLander-v3", categorical_action_encoding=categorical)
    student = SharedPWNet(wrap_teacher(load_demo_teacher(env), env=env), 6, 2)
    to_action = student.module[-1]
    logits = torch.randn(64, 4)
    logits[:8, 1] = logits[:8, 3] = logits[:8].max(-1).values + 1  # ties between actions 1 and 3
    logits[8:12] = 0.0  # all equal
    logits[12, 2] = float("nan")

    def action(logits, exploration):
        td = TensorDict(logits=logits, batch_size=logits.shape[:-1])
        if exploration is None:
            return to_action(td)["action"]
        with set_exploration_type(exploration):
            return to_action(td)["action"]

    dist = to_action.get_dist(TensorDict(logits=logits, batch_size=[64]))
    for exploration in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, None):
        greedy = action(logits, exploration)
        assert greedy.dtype == dist.mode.dtype and torch.equal(greedy, dist.mode)
    if categorical:
        assert (greedy[:8] == 1).all()  # the first of the tied maxima
    else:
        assert (greedy[:8, [1, 3]] == 1).all() and int(greedy[:8].sum()) == 16  # both maxima set
    assert env.action_spec.is_in(action(logits[20], ExplorationType.DETERMINISTIC))  # one state, no tie
    assert torch.equal(to_action(logits=logits), dist.mode)  # tensors as keywords, as TensorDictModules take them


def test_continuous_student_actions_in_spec(continuous_teacher):
    student = SharedPWNet(continuous_teacher, 4, 2, activations=["tanh", "identity"])
    with torch.no_grad():
        student.head.weight.mul_(100.0)  # push the identity output far outside [-1, 1]
    env = make_env("LunarLanderContinuous-v3")
    rollout = env.rollout(20, student)
    assert env.action_spec.is_in(rollout["action"])
    assert rollout["protopool", "output"].shape == (len(rollout), 2)


def test_head_formula_and_modes():
    torch.manual_seed(0)
    head = PrototypeHead(latent_dim=5, num_actions=3, num_prototypes=4, num_slots=2)
    z = torch.randn(7, 5)
    out, sim, sq, slot_sim, assign = head.eval()(z)
    phi_z, phi_p = head.projection(z), head.projection(head.prototypes)
    expected_sq = ((phi_z[:, None] - phi_p[None]) ** 2).sum(-1)
    torch.testing.assert_close(sq, expected_sq, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(sim, torch.log((expected_sq + 1) / (expected_sq + 1e-5)), rtol=1e-4, atol=1e-4)
    # eval: each slot holds exactly its argmax prototype
    hard = assign[0]
    assert set(hard.unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(hard.argmax(1), head.assigned_prototypes())
    # W: 1 on an action's own slots, 0 elsewhere; the output is W · slot similarities
    assert torch.equal(head.weight, torch.block_diag(*[torch.ones(1, 2)] * 3))
    torch.testing.assert_close(out, slot_sim.sum(-1))
    # training: a Gumbel-softmax sample, a distribution over prototypes per slot
    head.train().set_gumbel(scale=1.0, tau=1.0)
    soft = head(z)[4][0]
    torch.testing.assert_close(soft.sum(1), torch.ones(3, 2))
    assert ((soft > 0) & (soft < 1)).any()
    assert log_similarity(torch.tensor(0.0)) > log_similarity(torch.tensor(10.0)) > 0


def test_relu_output_is_exact_and_cannot_die():
    x = torch.randn(1000, requires_grad=True)
    assert torch.equal(pass_through_relu(x), torch.relu(x))
    # every pre-activation below zero: a plain ReLU would give no gradient at all
    dead = torch.full((4,), -2.0, requires_grad=True)
    ((pass_through_relu(dead) - torch.tensor([0.5, 0.5, 0.0, 0.0])) ** 2).sum().backward()
    assert (dead.grad[:2] < 0).all() and (dead.grad[2:] == 0).all()  # up towards gas, still where 0 is right


def test_bad_construction_is_explained(teacher):
    with pytest.raises(ValueError, match="at least one prototype"):
        SharedPWNet(teacher, num_prototypes=0)
    with pytest.raises(ValueError, match="activations"):
        SharedPWNet(teacher, 4, 2, activations=["tanh", "bogus", "relu", "relu"])
    student = SharedPWNet(teacher, 4, 2)
    with pytest.raises(ValueError, match="latent of size 7"):
        student.prototype_module(TensorDict({"latent": torch.randn(3, 7)}, [3]))


def test_student_is_a_collector_policy(teacher):
    student = SharedPWNet(teacher, 8, 2).eval()
    collector = Collector(make_env("LunarLander-v3"), student, frames_per_batch=64, total_frames=128)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch["protopool", "similarity"].shape == (64, 8)
    assert make_env("LunarLander-v3").action_spec.is_in(batch["action"])


def test_spec_mismatch(teacher):
    student = SharedPWNet(teacher, 4, 2)
    with pytest.raises(SpecMismatchError, match="action spec"):
        student.check_env(make_env("LunarLanderContinuous-v3"))
    student.check_env(make_env("LunarLander-v3"))


def test_discrete_student_samples_only_when_exploring(teacher):
    student = SharedPWNet(teacher, 8, 2).eval()
    td = make_env("LunarLander-v3").reset()
    with torch.no_grad():
        student.head.weight.zero_()  # equal logits: a sample is uniform over the 4 actions
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            greedy = {int(student(td.clone())["action"].argmax()) for _ in range(20)}
        with set_exploration_type(ExplorationType.RANDOM):
            sampled = {int(student(td.clone())["action"].argmax()) for _ in range(200)}
    assert len(greedy) == 1 and sampled == {0, 1, 2, 3}


def test_acting_student_follows_changes_of_its_prototypes(teacher, dataset):
    """Eval mode caches φ(prototypes) and the hard assignment: a push, a loaded state or a
    training step must still show in the next action."""
    from torchrl_protopool.training import push_prototypes

    student = SharedPWNet(teacher, 6, 2).eval()
    latent = dataset.latents(torch.arange(16))

    def sq_distance():
        with torch.no_grad():
            return student.head(latent)[2]

    before = sq_distance()
    assert torch.equal(before, sq_distance())  # served from the cache
    push_prototypes(student.head, dataset)
    pushed = sq_distance()
    assert not torch.equal(before, pushed) and torch.equal(pushed, student.head.train().eval().sq_distance(latent))
    state = SharedPWNet(teacher, 6, 2).head.state_dict()
    student.head.load_state_dict(state)
    reference = SharedPWNet(teacher, 6, 2)
    reference.head.load_state_dict(state)
    with torch.no_grad():
        assert torch.equal(sq_distance(), reference.head.eval()(latent)[2])
        held = student.head.assigned_prototypes()
        logits = student.head.assignment_logits
        logits.copy_(-logits)  # every slot now prefers another prototype
        assert not torch.equal(student.head.assignment().argmax(1), held)


def test_sizes_must_be_ints(teacher):
    for bad in (2.5, True, "8"):
        with pytest.raises(TypeError, match="num_prototypes must be an int"):
            SharedPWNet(teacher, bad, 2)


def test_a_box_other_than_minus_one_one_gets_a_scaled_tanh(tmp_path):
    """A TD3 actor's ±0.4 box (or any finite one): the student's output stays in it, and
    the activation survives a save and load; identity only where a dimension is unbounded."""
    from torchrl.data import Bounded, Unbounded
    from torchrl.modules import Actor

    from torchrl_protopool import SharedPWNet, StudentPolicy, wrap_teacher
    from torchrl_protopool.modules import activation, default_activations

    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    teacher = wrap_teacher(Actor(net, spec=Bounded(torch.tensor([-0.4, 0.0]), torch.tensor([0.4, 2.0]))))
    names = default_activations(teacher)
    assert names[0].startswith("tanh:") and names[1] == "relu"
    scaled = activation(names[0])
    assert scaled(torch.tensor([-50.0, 0.0, 50.0])).tolist() == pytest.approx([-0.4, 0.0, 0.4], abs=1e-6)
    student = SharedPWNet(teacher, 4, 2)
    out = student.head(torch.randn(64, 16) * 100)[0]
    assert out[:, 0].abs().max() <= 0.4 + 1e-6
    student.save(tmp_path / "s.pt")
    assert StudentPolicy.load(tmp_path / "s.pt", teacher).head.activations == names
    unbounded = wrap_teacher(Actor(net, spec=Unbounded(2)))
    assert default_activations(unbounded) == ["identity", "identity"]
    with pytest.raises(ValueError, match="tanh:LOW:HIGH"):
        activation("tanh:1:-1")
