"""PW-Net, PW-Net*, PW-Net**, BC-MLP: shapes, what trains, prototypes, W'."""

from __future__ import annotations

import pytest
import torch

from torchrl_protopool import (
    BCMLP,
    DistillConfig,
    Distiller,
    PrototypeDistillationLoss,
    PushSchedule,
    PWNet,
    PWNetStar,
    StudentPolicy,
    make_env,
    select_pwnet_prototypes,
)
from torchrl_protopool.modules.baselines import slots_from_weight


def test_slots_from_weight_reproduces_w_prime():
    w = torch.tensor([[-1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])  # CarRacing's W'
    assignment, slot_weight = slots_from_weight(w)
    assert assignment.shape == (3, 4, 2)
    sim = torch.rand(5, 4)
    slot_sim = torch.einsum("bm,nmk->bnk", sim, assignment)
    torch.testing.assert_close(slot_sim.flatten(1) @ slot_weight.T, sim @ w.T)


def test_automatic_prototypes_discrete(dataset, teacher):
    indices, w = select_pwnet_prototypes(dataset)
    labels = dataset.labels()
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    assert w == torch.eye(4).tolist()
    for action, idx in enumerate(indices):
        assert labels[idx] == action  # a real state of the right action ...
        own = latents[labels == action]
        nearest = (own - own.mean(0)).pow(2).sum(-1).argmin()
        assert torch.equal(latents[idx], own[nearest])  # ... nearest that action's mean latent


def test_automatic_prototypes_continuous(continuous_dataset):
    indices, w = select_pwnet_prototypes(continuous_dataset)
    actions = continuous_dataset.labels()
    w = torch.tensor(w)
    assert w.shape == (2, len(indices)) and (w != 0).sum(0).eq(1).all()  # each prototype drives one dimension
    for p, idx in enumerate(indices):
        dim = int(w[:, p].nonzero())
        sign = w[dim, p]
        assert idx == int((sign * actions[:, dim]).argmax())  # the most extreme state in that direction
    for dim in range(2):  # a "negative" prototype exactly where the teacher's actions go negative
        assert bool((w[dim] < 0).any()) == bool(actions[:, dim].min() < 0)


def _trainable(student: StudentPolicy) -> set[str]:
    return {name for name, p in student.head.named_parameters() if p.requires_grad}


def test_pwnet_only_projections_train(dataset, teacher, tmp_path):
    indices, w = select_pwnet_prototypes(dataset)
    student = PWNet(teacher, indices, w, prototype_latents=dataset.latents(indices))
    assert _trainable(student) == {"projection.w1", "projection.b1", "projection.w2", "projection.b2"}
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    protos_before = student.head.prototypes.detach().clone()
    assert torch.equal(protos_before, latents[indices])
    td = student(make_env("LunarLander-v3").reset())
    assert td["protopool", "similarity"].shape == (4,) and td["logits"].shape == (4,)
    # W' applied as given: logits are exactly W' · similarity
    torch.testing.assert_close(td["logits"], torch.tensor(w) @ td["protopool", "similarity"])
    cfg = DistillConfig(epochs=3, freeze_last=0, batch_size=64)
    history = Distiller(student, dataset, cfg, out_dir=tmp_path, logger=None, progress=False).fit()
    assert history[-1]["loss_distill"] < history[0]["loss_distill"]
    assert torch.equal(student.head.prototypes.detach(), protos_before)  # fixed
    assert torch.equal(student.head.weight, slots_from_weight(torch.tensor(w))[1])
    reloaded = StudentPolicy.load(tmp_path / "student.pt", teacher)
    assert isinstance(reloaded, PWNet) and torch.equal(reloaded.head.prototypes, student.head.prototypes)
    frozen = DistillConfig(epochs=2, freeze_last=1, batch_size=64)  # PW-Net has nothing but φ to train
    with pytest.raises(ValueError, match=r"nothing left to train.*freeze_last=0"):
        Distiller(student, dataset, frozen, logger=None, progress=False).fit()


@pytest.mark.parametrize("final_only", [True, False])
def test_pwnet_star_projection_schedules(dataset, teacher, final_only):
    student = PWNetStar(teacher, num_slots=2)
    head = student.head
    assert head.num_prototypes == 8 and _trainable(student) >= {"prototypes", "weight"}
    assert "assignment_logits" not in _trainable(student)
    assert head.assigned_prototypes().tolist() == [[0, 4], [1, 5], [2, 6], [3, 7]]  # k-means layout
    schedule = PushSchedule(start=1, every=1, final_only=final_only)
    cfg = DistillConfig(epochs=4, freeze_last=1, batch_size=64, push=schedule)
    history = Distiller(student, dataset, cfg, logger=None, progress=False).fit()
    projected = [h["epoch"] for h in history if h["pushed"]]
    assert projected == ([2] if final_only else [1, 2])  # PW-Net*: once, at the end of the free epochs
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    assert torch.equal(head.prototypes.detach(), latents[head.prototype_index])


def test_bc_mlp(dataset, teacher, continuous_teacher):
    student = BCMLP(teacher)
    td = student(make_env("LunarLander-v3").reset())
    assert td["logits"].shape == (4,)
    assert ("protopool", "similarity") not in td.keys(include_nested=True)
    loss = PrototypeDistillationLoss(student)
    assert set(loss(dataset.all_rows[:32]).keys()) == {"loss_distill"}
    history = Distiller(
        student, dataset, DistillConfig(epochs=3, freeze_last=0, batch_size=64), logger=None, progress=False
    ).fit()
    assert history[-1]["loss_distill"] < history[0]["loss_distill"]
    cont = BCMLP(continuous_teacher)
    assert make_env("LunarLanderContinuous-v3").action_spec.is_in(
        cont(make_env("LunarLanderContinuous-v3").reset())["action"]
    )
