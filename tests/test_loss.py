"""PrototypeDistillationLoss: terms, semantics and keys."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_protopool import PrototypeDistillationLoss, SharedPWNet
from torchrl_protopool.evaluation import dataset_fidelity
from torchrl_protopool.objectives import DEFAULT_CLUSTER_COEFFS, slot_orthogonality
from torchrl_protopool.training import DistillConfig, Distiller, FidelityGate


def test_orthogonality_hand_computed():
    # one action, three prototypes, two slots (columns)
    same = torch.tensor([[[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]]])
    disjoint = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])
    half = torch.tensor([[[0.5, 1.0], [0.5, 0.0], [0.0, 0.0]]])  # cos = 0.5 / (sqrt(0.5) * 1)
    assert slot_orthogonality(same).item() == pytest.approx(1.0)
    assert slot_orthogonality(disjoint).item() == pytest.approx(0.0)
    assert slot_orthogonality(half).item() == pytest.approx(1 / math.sqrt(2))
    # mean over actions: (1 + 0) / 2; taken over the prototype axis, not the slot axis
    assert slot_orthogonality(torch.cat([same, disjoint])).item() == pytest.approx(0.5)
    assert slot_orthogonality(torch.ones(2, 4, 1)).item() == 0.0


def _batch(teacher, n=16):
    torch.manual_seed(0)
    labels = torch.randint(0, 4, (n,))
    return TensorDict(
        {
            "latent": torch.randn(n, teacher.latent_dim),
            ("teacher", "action"): torch.nn.functional.one_hot(labels, 4),
            ("teacher", "logits"): torch.randn(n, 4),
        },
        [n],
    )


def test_terms_and_gradients(teacher):
    student = SharedPWNet(teacher, 8, 2).train()
    loss_fn = PrototypeDistillationLoss(student)
    losses = loss_fn(_batch(teacher))
    assert (
        set(losses.keys())
        == set(loss_fn.out_keys)
        == {"loss_distill", "loss_orthogonality", "loss_cluster", "loss_separation", "loss_l1"}
    )
    sum(losses.values()).backward()
    head = student.head
    assert head.prototypes.grad is not None and head.assignment_logits.grad is not None
    assert head.weight.grad is not None
    assert losses["loss_separation"] >= 0 and losses["loss_cluster"] <= 0  # similarities are ≥ 0
    assert losses["loss_l1"] == 0  # W starts at zero off its own slots


def test_cluster_pulls_to_own_and_separation_pushes_from_others(teacher):
    student = SharedPWNet(teacher, 4, 1).eval()
    head = student.head
    batch = _batch(teacher, 4)
    with torch.no_grad():
        head.prototypes.copy_(batch["latent"])  # state i sits exactly on prototype i
        head.assignment_logits.copy_(torch.eye(4).unsqueeze(-1) * 10)  # action i holds prototype i
    batch["teacher", "action"] = torch.eye(4, dtype=torch.long)
    loss_fn = PrototypeDistillationLoss(student, cluster_coeff=1.0, separation_coeff=1.0)
    losses = loss_fn(batch)
    on_own = math.log(1 / 1e-5)  # similarity at distance 0
    assert losses["loss_cluster"].item() == pytest.approx(-on_own, rel=1e-2)  # as low as it gets
    assert losses["loss_separation"].item() < 0.5 * on_own  # the other prototypes are away
    # mislabelled: far from their own prototypes, on top of another action's
    batch["teacher", "action"] = batch["teacher", "action"].roll(1, 0)
    mislabelled = loss_fn(batch)
    assert mislabelled["loss_cluster"].item() > 0.5 * -on_own
    assert mislabelled["loss_separation"].item() == pytest.approx(on_own, rel=1e-2)


def test_l1_only_off_action(teacher):
    student = SharedPWNet(teacher, 4, 2)
    with torch.no_grad():
        student.head.weight.add_(student.head.own_slots)  # own slots: no L1
    loss_fn = PrototypeDistillationLoss(student, l1_coeff=1.0)
    assert loss_fn(_batch(teacher))["loss_l1"].item() == 0.0
    with torch.no_grad():
        student.head.weight[0, -1] = -2.0
    assert loss_fn(_batch(teacher))["loss_l1"].item() == pytest.approx(2.0)


def test_kl_and_mse_and_set_keys(teacher, continuous_teacher):
    student = SharedPWNet(teacher, 4, 2).eval()
    batch = _batch(teacher)
    kl = PrototypeDistillationLoss(student, distill="kl")
    assert kl(batch)["loss_distill"] >= 0
    assert kl.in_keys.count(("teacher", "logits")) == 1
    with pytest.raises(ValueError, match="does not apply"):
        PrototypeDistillationLoss(student, distill="mse")

    # the KL term is F.kl_div's, bit for bit, but built from ops vmap batches (no per-member fallback)
    out = student.prototype_module(batch.clone())["logits"]
    expected = F.kl_div(out.log_softmax(-1), batch["teacher", "logits"].log_softmax(-1), log_target=True,
                        reduction="batchmean")  # fmt: skip
    assert torch.equal(kl(batch)["loss_distill"], expected)
    stacked = PrototypeDistillationLoss([student, SharedPWNet(teacher, 4, 2).eval()], distill="kl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PyTorch warns when an op has no batching rule
        assert stacked(torch.stack([batch, batch]))["loss_distill"].shape == (2,)

    ce = PrototypeDistillationLoss(student)
    ce.set_keys(teacher_action="expert")
    batch["expert"] = batch["teacher", "action"].roll(1, 0)
    moved = ce(batch)["loss_distill"]
    ce.set_keys(teacher_action=("teacher", "action"))
    assert moved != ce(batch)["loss_distill"]
    assert "expert" not in ce.in_keys

    cont = SharedPWNet(continuous_teacher, 4, 2).eval()
    c_loss = PrototypeDistillationLoss(cont)
    z = torch.randn(6, continuous_teacher.latent_dim)
    target = torch.rand(6, 2) * 2 - 1
    td = TensorDict({"latent": z, ("teacher", "action"): target}, [6])
    out = cont.prototype_module(td.clone())["protopool", "output"]
    assert c_loss(td)["loss_distill"].item() == pytest.approx(((out - target) ** 2).mean().item(), rel=1e-5)


def test_stacked_members_match_their_single_losses_and_gradients(teacher):
    """Several students in one loss (vmapped): each member's terms and gradients are those
    of its own single-student loss on its own batch (eval mode: no Gumbel noise)."""
    torch.manual_seed(1)
    members = [SharedPWNet(teacher, 6, 2).eval() for _ in range(3)]
    stacked = PrototypeDistillationLoss(members)
    singles = [PrototypeDistillationLoss(m) for m in members]
    batch = torch.stack([_batch(teacher, 8), _batch(teacher, 8).apply(lambda x: x.flip(0)), _batch(teacher, 8)])
    batch["latent"] = torch.randn(3, 8, teacher.latent_dim)
    out = stacked(batch)
    sum(out.values()).sum().backward()
    grads = stacked.student_network_params.get(("module", "prototypes")).grad
    for i, loss_fn in enumerate(singles):
        ref = loss_fn(batch[i])
        for key in loss_fn.out_keys:
            torch.testing.assert_close(out[key][i], ref[key])
        sum(ref.values()).backward()
        torch.testing.assert_close(grads[i], members[i].head.prototypes.grad)
    assert not torch.allclose(grads[0], grads[1])
    with pytest.raises(ValueError, match=r"\[3, batch\] tensordict"):
        stacked(batch[0])


def test_out_keys_follow_the_head_and_reduction(teacher):
    from torchrl_protopool import BCMLP

    batch = _batch(teacher)
    loss_fn = PrototypeDistillationLoss(SharedPWNet(teacher, 6, 2))
    assert sorted(loss_fn(batch).keys()) == sorted(loss_fn.out_keys) and len(loss_fn.out_keys) == 5
    mlp_loss = PrototypeDistillationLoss(BCMLP(teacher))
    assert mlp_loss.out_keys == ["loss_distill"] and list(mlp_loss(batch).keys()) == ["loss_distill"]
    student = SharedPWNet(teacher, 6, 2)
    student.eval()  # no Gumbel noise: the three reductions see the same assignment
    mean, total, none = (
        PrototypeDistillationLoss(student, reduction=r, distill="kl")(batch) for r in ("mean", "sum", "none")
    )
    assert none["loss_distill"].shape == (16,) and none["loss_cluster"].shape == (16,)
    assert none["loss_orthogonality"].shape == ()  # a property of the assignment, not of a state
    for key in ("loss_distill", "loss_cluster", "loss_separation"):
        torch.testing.assert_close(none[key].mean(), mean[key])
        torch.testing.assert_close(none[key].sum(), total[key])
    with pytest.raises(ValueError, match="reduction"):
        PrototypeDistillationLoss(student, reduction="max")


def test_renamed_labels_on_both_sides(teacher, dataset):
    """A teacher writing its labels elsewhere, and the loss reading them there."""
    from torchrl_protopool import keys, wrap_teacher

    label_key = ("expert", "action")
    renamed = wrap_teacher(teacher.actor, action_spec=teacher.action_spec, latent_dim=64, teacher_action_key=label_key)
    rows = dataset.rows(torch.arange(8), keys=["observation"]).clone()
    labelled = renamed.label(rows)
    assert label_key in labelled.keys(True) and keys.TEACHER_ACTION not in labelled.keys(True)
    loss_fn = PrototypeDistillationLoss(SharedPWNet(teacher, 4, 1))
    loss_fn.set_keys(teacher_action=label_key)
    assert torch.isfinite(loss_fn(labelled)["loss_distill"])


def test_cluster_coefficients_default_by_kind_of_student(teacher, continuous_teacher):
    discrete = PrototypeDistillationLoss(SharedPWNet(teacher, 4, 2))
    continuous = PrototypeDistillationLoss(SharedPWNet(continuous_teacher, 4, 2))
    pick = ("cluster", "separation")
    assert tuple(discrete.coeffs[k] for k in pick) == DEFAULT_CLUSTER_COEFFS["discrete"] == (0.0008, 0.00008)
    assert tuple(continuous.coeffs[k] for k in pick) == DEFAULT_CLUSTER_COEFFS["continuous"] == (0.0008, 0.00008)
    given = PrototypeDistillationLoss(SharedPWNet(continuous_teacher, 4, 2), cluster_coeff=0.5, separation_coeff=0)
    assert (given.coeffs["cluster"], given.coeffs["separation"]) == (0.5, 0)


def test_continuous_defaults_leave_the_student_more_faithful(continuous_teacher, continuous_dataset):
    """With the discrete students' cluster coefficient the cluster term outweighs a continuous
    student's MSE: the same run ends less faithful to the teacher's actions."""
    config = DistillConfig(epochs=12, freeze_last=3, val_fraction=0, seed=0, gate=FidelityGate(enabled=False))
    final_mse = {}
    for name, coeffs in (("continuous", {}), ("discrete", dict(cluster_coeff=0.008, separation_coeff=0.0008))):
        student = SharedPWNet(continuous_teacher, 4, 2)
        distiller = Distiller(
            student, continuous_dataset, replace(config, **coeffs), seeds=range(4), logger=None, progress=False
        )
        assert (distiller.loss_module.coeffs["cluster"], distiller.loss_module.coeffs["separation"]) == (
            coeffs.get("cluster_coeff", 0.0008),
            coeffs.get("separation_coeff", 0.00008),
        )
        distiller.fit()
        mse = [dataset_fidelity(s, continuous_teacher, continuous_dataset)["dataset_mse"] for s in distiller.students]
        final_mse[name] = sum(mse) / len(mse)  # over 4 seeds: one seed's draw can go either way
    assert final_mse["continuous"] < 0.9 * final_mse["discrete"], final_mse
