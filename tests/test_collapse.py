"""The collapse guard: a collapsed assignment is found and repaired, a healthy one is left alone."""

from __future__ import annotations

import pytest
import torch

from torchrl_protopool import CheckpointError, DistillConfig, Distiller, PushSchedule, SharedPWNet
from torchrl_protopool.checkpoint import load_checkpoint, save_checkpoint
from torchrl_protopool.explain import interpretability_metrics
from torchrl_protopool.training import init as init_module
from torchrl_protopool.training.collapse import assignment_collapse, reseed_collapsed, worst_fit_states
from torchrl_protopool.training.init import init_prototypes


@torch.no_grad()
def _collapse(head, margin=10.0):
    """Every action's slot k on prototype k: all actions share the first K prototypes."""
    head.assignment_logits.zero_()
    for k in range(head.num_slots):
        head.assignment_logits[:, k, k] = margin


def _student(teacher, dataset, m, k, collapsed):
    torch.manual_seed(0)
    student = SharedPWNet(teacher, m, k)
    init_prototypes(student.head, dataset, "kmeans")
    if collapsed:
        _collapse(student.head)
    else:  # each slot on a prototype of its own
        with torch.no_grad():
            student.head.assignment_logits.zero_()
            for n in range(student.head.num_actions):
                for s in range(k):
                    student.head.assignment_logits[n, n * k + s, s] = 1.0
    return student


@pytest.mark.parametrize("which", ["discrete", "continuous"])
def test_a_collapsed_student_is_repaired_onto_its_worst_fit_states(which, request):
    teacher = request.getfixturevalue("teacher" if which == "discrete" else "continuous_teacher")
    dataset = request.getfixturevalue("dataset" if which == "discrete" else "continuous_dataset")
    n = teacher.num_actions
    student = _student(teacher, dataset, n * 2, 2, collapsed=True)  # as many prototypes as slots
    head = student.head
    found = assignment_collapse(head)
    assert found["collapsed"] and len(found["unused"]) == n * 2 - 2
    assert interpretability_metrics(student, dataset, purity_k=5)["shared"] == [0, 1]  # held by every action
    allowed = torch.ones(len(dataset), dtype=torch.bool)
    allowed[::3] = False  # e.g. held-out rows: never a prototype
    worst = worst_fit_states(head, dataset, len(found["unused"]), allowed)
    assert allowed[worst[worst >= 0]].all()
    error = _per_action_error(head, dataset, allowed)
    repaired = reseed_collapsed(head, dataset, allowed=allowed)
    assert repaired == n * 2 - 2
    after = assignment_collapse(head)
    assert after == {"unused": [], "duplicates": [], "collapsed": False}  # every prototype held by one slot
    assert interpretability_metrics(student, dataset, purity_k=5)["shared"] == []
    slots = head.assigned_prototypes()
    assert len(slots.unique()) == n * 2
    # the re-seeded prototypes are the training states fitted worst for their slot's action
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    for proto in found["unused"]:
        action = int((slots == proto).any(-1).nonzero())
        row = int(head.prototype_index[proto])
        assert row in worst[:, action].tolist() and allowed[row]
        assert error[row, action] >= error[:, action].topk(len(found["unused"])).values[-1]
        assert torch.equal(head.prototypes[proto], latents[row])


@torch.no_grad()
def _per_action_error(head, dataset, allowed):
    """[rows, N] the distillation error of each state on each action, from scratch: the squared
    error per dimension (continuous), the cross-entropy on the teacher's action (discrete);
    −inf where a row is not allowed or (discrete) is another action's state."""
    rows = dataset.all_rows
    output = head.eval()(rows["latent"].as_subclass(torch.Tensor))[0]
    label = rows["teacher", "action"].as_subclass(torch.Tensor)
    if dataset.discrete:
        ce = torch.nn.functional.cross_entropy(output, label.argmax(-1), reduction="none")
        error = torch.where(label.bool(), ce.unsqueeze(1), -float("inf"))
    else:
        error = (output - label).pow(2)
    head.train()
    return torch.where(allowed.unsqueeze(1), error, -float("inf"))


def test_a_healthy_student_is_left_untouched(teacher, dataset):
    head = _student(teacher, dataset, 8, 2, collapsed=False).head
    assert not assignment_collapse(head)["collapsed"]
    before = {k: v.clone() for k, v in head.state_dict().items()}
    assert reseed_collapsed(head, dataset) == 0
    assert all(torch.equal(v, before[k]) for k, v in head.state_dict().items())
    # sharing with no unused prototype to move to is not a collapse: there is nowhere to go
    small = _student(teacher, dataset, 2, 2, collapsed=True).head
    assert assignment_collapse(small)["unused"] == [] and reseed_collapsed(small, dataset) == 0


def _collapsing_start(monkeypatch):
    """Distiller's k-means start, then every action's slots on the same prototypes."""
    monkeypatch.setattr(init_module, "align_assignment", _collapse)


def _config(guard):
    return DistillConfig(epochs=6, freeze_last=2, batch_size=64, push=PushSchedule(start=1), collapse_guard=guard)


def test_the_distiller_guard_repairs_records_and_resumes_exactly(teacher, dataset, tmp_path, monkeypatch):
    _collapsing_start(monkeypatch)
    off = SharedPWNet(teacher, 8, 2)
    history = Distiller(off, dataset, _config(False), logger=None, progress=False).fit()
    assert assignment_collapse(off.head)["collapsed"]  # the slots stay where they started
    assert all(h["reseeded"] == [0] for h in history)
    on = SharedPWNet(teacher, 8, 2)
    history = Distiller(on, dataset, _config(True), out_dir=tmp_path / "a", logger=None, progress=False).fit()
    assert not assignment_collapse(on.head)["collapsed"]
    # 4 actions × 2 slots on 2 prototypes: 6 duplicate slots, 6 unused prototypes
    assert history[1]["pushed"] and history[1]["reseeded"] == [6]
    assert sum(h["reseeded"][0] for h in history) == 6  # once repaired, it stays repaired
    part = SharedPWNet(teacher, 8, 2)
    Distiller(part, dataset, _config(True), out_dir=tmp_path / "b", logger=None, progress=False).fit(until_epoch=2)
    resumed = SharedPWNet(teacher, 8, 2)  # a new process would start from fresh objects
    Distiller(resumed, dataset, _config(True), out_dir=tmp_path / "b", logger=None, progress=False).fit()
    for name, value in on.head.state_dict().items():
        assert torch.equal(value, resumed.head.state_dict()[name]), name


def test_a_checkpoint_from_before_the_guard_resumes_as_it_ran(teacher, dataset, tmp_path):
    """Such a checkpoint records no ``collapse_guard``: it ran without one, and resumes so."""
    Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(False), out_dir=tmp_path, logger=None, progress=False).fit(
        until_epoch=2
    )
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt", "distiller")
    del ckpt.config["distill"]["collapse_guard"]
    save_checkpoint(tmp_path / "checkpoint.pt", "distiller", ckpt.config, ckpt.state)
    with pytest.raises(CheckpointError, match="collapse_guard"):
        Distiller(
            SharedPWNet(teacher, 6, 2), dataset, _config(True), out_dir=tmp_path, logger=None, progress=False
        ).fit()
    resumed = Distiller(
        SharedPWNet(teacher, 6, 2), dataset, _config(False), out_dir=tmp_path, logger=None, progress=False
    )
    assert len(resumed.fit()) == 6
