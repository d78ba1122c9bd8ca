"""Tests of the explanations (deletion, ablation in the env, stability, compactness, seed
consistency), each on a student built by hand so that its answer is known."""

from __future__ import annotations

import copy
import json
import sys

import pytest
import torch
from torch import nn

from torchrl_protopool import ProtopoolError, SharedPWNet, keys, make_env
from torchrl_protopool.data import TeacherDataset, episode_split, new_buffer
from torchrl_protopool.explain import (
    ExplanationInputError,
    ablation_returns,
    compactness,
    deletion_curve,
    explanation_stability,
    prototype_consistency,
)
from torchrl_protopool.modules.teacher import action_index
from torchrl_protopool.training import push_prototypes

#: the demo teacher's LunarLander: N = 4 actions, a 64-d tanh latent; the driven student's pool
N, M, K = 4, 8, 2


def column(action: int, slot: int, k: int = K) -> int:
    """W's column of slot ``slot`` of ``action`` (slot similarities are flattened [N, K])."""
    return action * k + slot


def hold(head, holders: dict[tuple[int, int], int]) -> None:
    """A hard assignment: slot (action, slot) holds prototype ``holders[action, slot]``."""
    logits = torch.full_like(head.assignment_logits, -10.0)
    for (action, slot), proto in holders.items():
        logits[action, proto, slot] = 10.0
    head.assignment_logits.copy_(logits)


def centre(dataset: TeacherDataset) -> torch.Tensor:
    return dataset.all_rows[dataset.latent_key].as_subclass(torch.Tensor).float().mean(0)


@torch.no_grad()
def driven_student(teacher, dataset) -> SharedPWNet:
    """φ = identity; slot (n, k) holds prototype k·N + n; prototype 0 sits at the dataset's mean
    latent, 1 at distance ≥ 8 of every tanh latent, the others far away. W is 0 except 100 on
    action 0's slot of prototype 0 and 1 on action 1's slot of prototype 1: every decision is
    action 0, driven by prototype 0; without it, action 1 (by prototype 1). Prototypes 2..7
    have no weight in W."""
    torch.manual_seed(0)
    student = SharedPWNet(teacher, M, K, projection=nn.Identity())
    head = student.head
    c = centre(dataset)
    far = torch.stack([c] + [c + 3.0] + [c + 10.0 * j for j in range(2, M)])
    head.prototypes.copy_(far)
    hold(head, {(n, k): k * N + n for n in range(N) for k in range(K)})
    weight = torch.zeros_like(head.weight)
    weight[0, column(0, 0)] = 100.0
    weight[1, column(1, 0)] = 1.0
    head.weight.copy_(weight)
    return student.eval()


def test_the_mask_removes_prototypes_and_leaves_the_default_forward_alone(teacher, dataset, tmp_path):
    torch.manual_seed(0)
    student = SharedPWNet(teacher, M, K).eval()
    head = student.head
    latent = dataset.latents(torch.arange(40))
    before = head(latent)
    assert head.prototype_mask is None and "prototype_mask" not in head.state_dict()
    with head.ablated([2, 5]):
        out, sim, sq, _, _ = head(latent)
    assert torch.equal(sim[:, [2, 5]], torch.zeros(40, 2)) and torch.equal(sq, before[2])
    keep = [i for i in range(M) if i not in (2, 5)]
    assert torch.equal(sim[:, keep], before[1][:, keep]) and not torch.equal(out, before[0])
    per_state = torch.randint(0, M, (40, 1), generator=torch.Generator().manual_seed(1))
    with head.ablated(per_state):  # one prototype removed per state, each its own
        sim = head(latent)[1]
    assert torch.equal(sim.gather(1, per_state), torch.zeros(40, 1))
    assert int((sim == 0).sum()) == 40
    assert head.prototype_mask is None
    after = head(latent)  # bit for bit the same as before any ablation
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    student.save(tmp_path / "s.pt")  # a checkpoint holds no mask: old ones load as they did
    loaded = SharedPWNet.load(tmp_path / "s.pt", teacher).head(latent)
    assert all(torch.equal(a, b) for a, b in zip(loaded, before, strict=True))
    with pytest.raises(IndexError, match=r"\[0, 8\)"):
        with head.ablated([M]):
            pass


def test_deleting_the_named_prototype_destroys_agreement_and_random_deletion_mostly_does_not(teacher, dataset):
    student = driven_student(teacher, dataset)
    _, held_out, _ = episode_split(dataset, 0.34, seed=0)
    rows = dataset.rows(held_out)
    state = torch.random.get_rng_state()
    curve = deletion_curve(student, rows, ks=(0, 1), random_repeats=5, seed=3)
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's stream is untouched
    assert curve["metric"] == "accuracy" and curve["states"] == len(held_out)
    # k = 0 is the student; without its top prototype (always 0) every decision flips to action 1
    assert curve["explanation"]["student"] == [1.0, 0.0]
    # a random prototype is prototype 0 one time in 8
    assert 0.8 < curve["random"]["student"][1] < 0.95
    assert curve["ratio"]["student"] < 0.6
    # the teacher's curve: at k = 0 the fraction of its labels that are action 0 (the student's only action)
    teacher_noop = float((action_index(rows[keys.TEACHER_ACTION]) == 0).float().mean())
    assert curve["explanation"]["teacher"][0] == pytest.approx(teacher_noop)
    assert curve["area"]["explanation"]["student"] == pytest.approx(0.5)
    assert json.loads(json.dumps(curve)) == curve
    assert deletion_curve(student, rows, ks=(0, 1), seed=3) == curve  # seeded
    # a whole dataset, and a rollout that holds observations only (encoded, no teacher labels)
    whole = deletion_curve(student, dataset, ks=(0, 1))
    assert whole["explanation"]["student"] == [1.0, 0.0] and whole["states"] == len(dataset)
    rollout = make_env("LunarLander-v3").rollout(20, student).select("observation")
    live = deletion_curve(student, rollout, ks=(1,))
    assert live["explanation"] == {"student": [0.0], "teacher": None}
    with pytest.raises(ExplanationInputError, match="ks must be") as err:
        deletion_curve(student, rows, ks=(0, M + 1))
    assert isinstance(err.value, ProtopoolError) and isinstance(err.value, ValueError)


@torch.no_grad()
def test_deletion_of_a_continuous_student_reports_mse(continuous_teacher, continuous_dataset):
    """Dimension 0's output is tanh(similarity to prototype 0), dimension 1's is 0: without
    prototype 0 both are 0, so the MSE to the student is mean(tanh(sim₀)²) / 2."""
    torch.manual_seed(0)
    student = SharedPWNet(continuous_teacher, 4, 1, projection=nn.Identity())
    head = student.head
    c = centre(continuous_dataset)
    head.prototypes.copy_(torch.stack([c, c + 10.0, c + 20.0, c + 30.0]))
    hold(head, {(0, 0): 0, (1, 0): 1})
    head.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 0.0]]))
    student.eval()
    curve = deletion_curve(student, continuous_dataset, ks=(0, 1), random_repeats=8)
    assert curve["metric"] == "mse" and curve["explanation"]["student"][0] == 0.0
    sim0 = head(continuous_dataset.latents(torch.arange(len(continuous_dataset))))[1][:, 0]
    expected = float((torch.tanh(sim0) ** 2).mean() / 2)
    assert curve["explanation"]["student"][1] == pytest.approx(expected, rel=1e-4)
    assert 0 < curve["random"]["student"][1] < expected / 2  # prototype 0 one time in 4
    assert curve["ratio"]["student"] > 2  # above 1: faithful, for an MSE
    assert isinstance(curve["explanation"]["teacher"][1], float)


@torch.no_grad()
def test_a_prototype_without_weight_changes_nothing_and_its_ablation_costs_no_return(teacher, dataset):
    student = driven_student(teacher, dataset)
    head = student.head
    latent = dataset.latents(torch.arange(len(dataset)))
    full = head(latent)[0]
    with head.ablated([7]):  # no weight in W: the output is the same, bit for bit
        assert torch.equal(head(latent)[0], full)
    with head.ablated([0]):
        assert not torch.equal(head(latent)[0].argmax(-1), full.argmax(-1))
    result = ablation_returns(
        student, lambda: make_env("LunarLander-v3", max_episode_steps=200), episodes=2, prototypes=[7, 0], num_envs=1
    )
    assert [a["prototype"] for a in result["ablations"]] == [7, 0] and result["episodes"] == 2
    zero, driver = result["ablations"]
    assert zero["returns"] == result["baseline"]["returns"]
    assert zero["drop_mean"] == 0.0 and zero["drop_se"] == 0.0
    # without prototype 0 the lander fires its left engine instead of doing nothing: other episodes
    assert driver["returns"] != result["baseline"]["returns"]
    drops = [b - a for b, a in zip(result["baseline"]["returns"], driver["returns"], strict=True)]
    assert driver["drop_mean"] == pytest.approx(sum(drops) / 2)
    assert json.loads(json.dumps(result)) == result
    with pytest.raises(ExplanationInputError, match="indices in"):
        ablation_returns(student, lambda: make_env("LunarLander-v3"), prototypes=[M])


def _without_observations(dataset: TeacherDataset) -> TeacherDataset:
    rows = dataset.all_rows.to_tensordict().exclude("observation")
    buffer = new_buffer(len(rows))
    buffer.extend(rows)
    return TeacherDataset(buffer, dict(dataset.meta))


@torch.no_grad()
def test_constant_similarities_are_perfectly_stable_and_real_ones_move(teacher, dataset):
    torch.manual_seed(0)
    projection = nn.Linear(teacher.latent_dim, 4)
    student = SharedPWNet(teacher, M, K, projection=projection)
    student.head.projection.weight.zero_()  # φ ≡ 0: every similarity is log(1 / 1e-5), whatever the state
    student.head.projection.bias.zero_()
    state = torch.random.get_rng_state()
    stable = explanation_stability(student, dataset, noise_scales=(0.01, 0.1, 1.0))
    assert torch.equal(torch.random.get_rng_state(), state)
    assert stable["perturbed"] == "observation" and stable["states"] == len(dataset)
    assert stable["top_unchanged"] == [1.0] * 3 and stable["top3_unchanged"] == [1.0] * 3
    assert stable["decision_unchanged"] == [1.0] * 3 and stable["ris_median"] == [0.0] * 3
    assert stable["consecutive"]["top_unchanged"] == 1.0
    assert stable["consecutive"]["pairs"] == len(dataset) - dataset.meta["episodes"]
    assert json.loads(json.dumps(stable)) == stable
    # prototypes on real states and a random φ: a state moved by its own spread changes its explanation
    torch.manual_seed(0)
    moving = SharedPWNet(teacher, M, K)
    push_prototypes(moving.head, dataset)
    moved = explanation_stability(moving, dataset, noise_scales=(0.01, 1.0), seed=1)
    assert moved["top_unchanged"][1] < 1.0 and moved["top3_unchanged"][1] < moved["top3_unchanged"][0]
    assert moved["ris_median"][1] > 0
    assert explanation_stability(moving, dataset, noise_scales=(0.01, 1.0), seed=1) == moved
    # without observations the noise goes on the latent, and says so
    bare = _without_observations(dataset)
    assert explanation_stability(student, bare, noise_scales=(0.1,))["perturbed"] == "latent"
    with pytest.raises(ExplanationInputError, match="on='latent'"):
        explanation_stability(student, bare, on="observation")


@torch.no_grad()
def test_compactness_counts_the_prototypes_behind_the_decisions(teacher, dataset):
    student = driven_student(teacher, dataset)
    c = compactness(student, dataset, teacher=teacher)
    assert c["prototypes_needed"] == {"0.9": 1, "0.99": 1} and c["order"][0] == 0
    assert c["usage"][0] == 1.0 and c["decisions"] == len(dataset)
    assert c["readable_parameters"] == {"prototypes": M * 64, "slots": N * K, "weight": N * N * K, "total": 552}
    assert c["teacher_parameters"] == sum(p.numel() for p in teacher.actor.parameters())
    assert c["readable_over_teacher"] == pytest.approx(552 / c["teacher_parameters"])
    assert c["projection_parameters"] == 0 and compactness(student, dataset)["teacher_parameters"] is None
    # two prototypes, each deciding the states nearer it: the coverage follows their shares
    head = student.head
    latent = dataset.latents(torch.arange(len(dataset)))
    head.prototypes[0] = latent[0]
    head.prototypes[1] = latent[-1]
    head.weight[0, column(0, 0)] = 1.0
    split = compactness(student, dataset)
    nearer_first = (latent - latent[0]).norm(dim=-1) < (latent - latent[-1]).norm(dim=-1)
    share = float(nearer_first.float().mean())
    assert split["usage"][:2] == pytest.approx([share, 1 - share])
    assert split["prototypes_needed"]["0.99"] == (1 if max(share, 1 - share) >= 0.99 else 2) == 2
    with pytest.raises(ExplanationInputError, match="levels"):
        compactness(student, dataset, levels=(0.0,))


@torch.no_grad()
def test_a_run_is_consistent_with_itself_and_not_with_other_episodes(teacher, dataset, monkeypatch):
    episode = dataset.all_rows[keys.EPISODE].as_subclass(torch.Tensor)
    first, second = (torch.nonzero(episode == e)[:, 0] for e in (0, 1))
    torch.manual_seed(0)
    a, b = SharedPWNet(teacher, 6, 2), SharedPWNet(teacher, 6, 2)
    spaced = first[torch.arange(6) * 30]  # 6 states of episode 0, 30 steps apart
    a.head.prototypes.copy_(dataset.latents(spaced))
    same = prototype_consistency(a, a, dataset)
    assert same["consistency"] == 1.0 and same["matching"] == "hungarian"
    assert same["nearest_a"] == spaced.tolist() and same["distance"] == [0.0] * 6
    assert json.loads(json.dumps(same)) == same
    b.head.prototypes.copy_(dataset.latents(second[:6]))  # states of another episode
    assert prototype_consistency(a, b, dataset)["consistency"] == 0.0
    b.head.prototypes.copy_(dataset.latents(spaced + 3))  # 3 steps later in the same episode
    assert prototype_consistency(a, b, dataset, neighbourhood=5)["consistency"] == 1.0
    assert prototype_consistency(a, b, dataset, neighbourhood=2)["consistency"] == 0.0
    half = torch.cat([spaced[:3], second[:3]])
    b.head.prototypes.copy_(dataset.latents(half))
    assert prototype_consistency(a, b, dataset)["consistency"] == 0.5
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)  # no scipy: a greedy matching
    greedy = prototype_consistency(a, a, dataset)
    assert greedy["matching"] == "greedy" and greedy["consistency"] == 1.0


@torch.no_grad()
def test_the_measures_are_the_same_where_the_student_runs(teacher, dataset, device):
    student = copy.deepcopy(driven_student(teacher, dataset)).to(device)  # a copy: the fixture's teacher stays
    curve = deletion_curve(student, dataset, ks=(0, 1), seed=3)
    assert curve == deletion_curve(driven_student(teacher, dataset), dataset, ks=(0, 1), seed=3)
    assert curve["explanation"]["student"] == [1.0, 0.0]
    assert compactness(student, dataset)["prototypes_needed"] == {"0.9": 1, "0.99": 1}
    assert explanation_stability(student, dataset, noise_scales=(0.1,))["states"] == len(dataset)
    assert prototype_consistency(student, student, dataset)["consistency"] == 1.0
