"""Editing a trained student: drop, pin and fix prototypes, refit what is left free, compare
before and after; the ``protopool edit`` command; students on chosen states (``from_states``)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import BCMLP, DistillConfig, Distiller, PushSchedule, SharedPWNet, StudentPolicy, keys
from torchrl_protopool.checkpoint import save_checkpoint
from torchrl_protopool.cli import main
from torchrl_protopool.evaluation import compare_edit
from torchrl_protopool.modules.prototype_head import EDIT_BUFFERS
from torchrl_protopool.modules.teacher import action_index
from torchrl_protopool.runs import write_run
from torchrl_protopool.training import EditError, edit_student, from_states
from torchrl_protopool.training.editing import PROTOTYPE_REFIT_EPOCHS
from torchrl_protopool.training.gate import FidelityGate

#: the demo teacher's LunarLander: N = 4 actions; the students' pool
N, M, K = 4, 8, 2
#: a short refit: the tests check what moves, not how far
EPOCHS = 3


def column(action: int, slot: int) -> int:
    """W's column of slot ``slot`` of ``action`` (slot similarities are flattened [N, K])."""
    return action * K + slot


def actions(student: StudentPolicy, dataset) -> torch.Tensor:
    """The student's greedy actions (class indices) on every state of the dataset."""
    td = TensorDict({dataset.latent_key: dataset.latents(torch.arange(len(dataset)))}, [len(dataset)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return action_index(student.eval().act_from_latent(td).get(keys.ACTION))


@torch.no_grad()
def centroid_student(teacher, dataset) -> SharedPWNet:
    """A student built by hand: φ = identity; prototype a (a < 4) sits at the mean latent of the
    states where the teacher chose action a, prototypes 4..7 far away; slot (a, 0) holds
    prototype a, slot (a, 1) holds 4 + a, and slot (0, 0)'s second choice is prototype 4.
    With W = 1 on each action's own slots it picks the action whose centroid is nearest, so
    action 0's decisions rest on prototype 0 alone."""
    torch.manual_seed(0)
    student = SharedPWNet(teacher, M, K, projection=nn.Identity())
    head = student.head
    latents, labels = dataset.latents(torch.arange(len(dataset))), dataset.labels()
    centroids = torch.stack([latents[labels == a].mean(0) for a in range(N)])
    far = latents.mean(0) + 10.0 * torch.arange(1, N + 1).unsqueeze(1)
    head.prototypes.copy_(torch.cat([centroids, far]))
    logits = torch.full_like(head.assignment_logits, -10.0)
    for a in range(N):
        logits[a, a, 0] = logits[a, N + a, 1] = 10.0
    logits[0, N, 0] = 0.0  # where slot (0, 0) goes when prototype 0 is dropped
    head.assignment_logits.copy_(logits)
    head.weight.copy_(head.own_slots)
    return student.eval()


@pytest.fixture(scope="module")
def run(teacher, dataset, tmp_path_factory) -> Path:
    """A distillation run folder: student.pt (P8-S2, 6 epochs, pushes from epoch 1) and run.json."""
    folder = tmp_path_factory.mktemp("edit") / "distill"
    torch.manual_seed(0)
    config = DistillConfig(epochs=6, freeze_last=2, push=PushSchedule(start=1), gate=FidelityGate(enabled=False))
    Distiller(SharedPWNet(teacher, M, K), dataset, config, out_dir=folder, logger=None, progress=False).fit()
    write_run(folder, teacher="demo", weights=None, data=dataset.path, student=folder / "student.pt")
    return folder


@pytest.fixture
def trained(run, teacher) -> StudentPolicy:
    return StudentPolicy.load(run / "student.pt", teacher)


def test_dropping_a_prototype_that_drives_nothing_changes_no_action(teacher, dataset):
    student = centroid_student(teacher, dataset)
    with torch.no_grad():
        student.head.weight[:, column(0, 0)] = 0.0  # prototype 0's slot passes nothing on
    result = edit_student(student, dataset, drop=[0], refit="none")
    # the slot re-picked its best remaining prototype, and nothing else moved
    assert result.student.head.assigned_prototypes()[0, 0].item() == N
    assert result.changed["slots"] == {"0:0": [0, N]}
    assert result.changed["decisions_changed"] == 0.0
    assert torch.equal(actions(result.student, dataset), actions(student, dataset))
    assert not student.head.edited  # the original is left as it was


def test_dropping_the_prototype_decisions_rest_on_changes_them_and_a_refit_recovers(teacher, dataset):
    student = centroid_student(teacher, dataset)
    before = actions(student, dataset)
    assert (before == 0).any()  # prototype 0 decides some states
    dropped = edit_student(student, dataset, drop=[0], refit="none")
    after = actions(dropped.student, dataset)
    assert not (after == 0).any() and dropped.changed["decisions_changed"] == pytest.approx(
        (before == 0).double().mean().item()
    )
    refitted = edit_student(student, dataset, drop=[0], refit="weights", epochs=EPOCHS)
    fidelity = compare_edit(dropped.student, refitted.student, None, dataset, episodes=0, teacher=teacher)["fidelity"]
    assert fidelity["edited"]["dataset_accuracy"] > fidelity["original"]["dataset_accuracy"] + 0.02, fidelity
    held = refitted.held_out
    assert (
        held["refitted"]["val_accuracy"] > held["edited"]["val_accuracy"] == dropped.held_out["edited"]["val_accuracy"]
    )
    assert refitted.changed["weight_change"] > 0 and len(refitted.history) == EPOCHS
    # W alone trained: the prototypes, φ and the assignment are where they were
    head, edited = student.head, refitted.student.head
    assert torch.equal(edited.prototypes, head.prototypes) and torch.equal(
        edited.assignment_logits, head.assignment_logits
    )


def test_pinned_prototypes_stay_on_their_states_through_a_refit_training_and_save_load(
    trained, dataset, teacher, tmp_path
):
    row, near = 17, 123
    observation = dataset.rows([near], [keys.OBSERVATION])[keys.OBSERVATION][0] + 1e-3
    result = edit_student(trained, dataset, pin={1: row}, pin_nearest={2: observation}, refit="weights+assignment",
                          epochs=EPOCHS)  # fmt: skip
    head = result.student.head
    assert result.edits["pinned"] == {1: row, 2: near} and result.edits["pin_nearest"][2]["row"] == near
    expected = dataset.latents([row, near])
    assert torch.equal(head.prototypes[[1, 2]], expected) and head.prototype_index[[1, 2]].tolist() == [row, near]
    # a full training run on top (prototypes trained, pushed after every epoch) moves the others, not these
    others = head.prototypes[[0, 3]].clone()
    config = DistillConfig(epochs=3, freeze_last=1, push=PushSchedule(start=0, every=1))
    Distiller(result.student, dataset, config, logger=None, progress=False, warm_start=True).fit()
    assert torch.equal(head.prototypes[[1, 2]], expected) and head.prototype_index[[1, 2]].tolist() == [row, near]
    assert not torch.equal(head.prototypes[[0, 3]], others)
    result.student.save(tmp_path / "pinned.pt")
    loaded = StudentPolicy.load(tmp_path / "pinned.pt", teacher).head
    assert torch.equal(loaded.prototypes[[1, 2]], expected) and loaded.edits() == head.edits()


def test_a_fixed_slot_keeps_its_prototype_through_an_assignment_refit(trained, dataset):
    held = trained.head.assigned_prototypes()
    proto = next(m for m in range(M) if m != held[1, 0])
    learned = edit_student(trained, dataset, fix={(1, 0): proto}, refit="weights+assignment", epochs=EPOCHS)
    head = learned.student.head
    assert head.assigned_prototypes()[1, 0].item() == proto and head.fixed_slots[1, 0].item() == proto
    for mode in (True, False):  # the forward's assignment too: a Gumbel sample while training, the argmax acting
        assignment = head.train(mode)(dataset.latents([0]))[4][0]
        assert torch.equal(assignment[1, :, 0], torch.eye(M)[proto])
    head.eval()
    assert not torch.equal(head.assignment_logits, trained.head.assignment_logits)  # the assignment did train
    assert learned.changed["slots"]["1:0"] == [held[1, 0].item(), proto]
    # a W refit leaves the logits exactly as they were, and frees the slots it held meanwhile
    weights = edit_student(trained, dataset, fix={(1, 0): proto}, refit="weights", epochs=EPOCHS).student.head
    assert torch.equal(weights.assignment_logits, trained.head.assignment_logits)
    assert (weights.fixed_slots >= 0).sum().item() == 1 and weights.assigned_prototypes()[1, 0].item() == proto


def test_a_prototype_refit_moves_the_free_prototypes_onto_real_states_and_holds_the_rest(trained, dataset):
    """After a drop, refit="weights+prototypes" trains the prototypes not dropped or pinned,
    then pushes them onto training states (each one a dataset row's latent); the slots keep
    their prototypes, the pinned one its state, and the fidelity lost to the drop comes back."""
    row = 40
    result = edit_student(trained, dataset, drop=[0], pin={1: row}, refit="weights+prototypes", epochs=4)
    head, before = result.student.head, trained.head
    free = list(range(2, M))
    assert not torch.equal(head.prototypes[free], before.prototypes[free])  # they trained
    pushed = head.prototype_index[free]
    assert (pushed >= 0).all() and torch.equal(head.prototypes[free], dataset.latents(pushed))  # real states
    assert torch.equal(head.prototypes[1], dataset.latents([row])[0]) and head.prototype_index[1].item() == row
    assert torch.equal(head.assignment_logits, before.assignment_logits) and 0 not in head.assigned_prototypes()
    held = result.held_out
    assert held["refitted"]["val_accuracy"] > held["edited"]["val_accuracy"], held
    assert len(result.history) == 4


def test_checkpoints_written_before_edits_load_with_none(trained, teacher, dataset, tmp_path):
    state = {k: v for k, v in trained.head.state_dict().items() if k.split(".")[-1] not in EDIT_BUFFERS}
    assert len(state) == len(trained.head.state_dict()) - len(EDIT_BUFFERS)
    config = {"class": "SharedPWNet", **trained.student_config(), "trained_on": trained.trained_on}
    save_checkpoint(tmp_path / "old.pt", "student", config, {"head": state})
    old = StudentPolicy.load(tmp_path / "old.pt", teacher)
    assert not old.head.edited and old.head.edits() == {"dropped": [], "pinned": {}, "fixed": {}}
    assert torch.equal(actions(old, dataset), actions(trained, dataset))
    latent = dataset.latents(torch.arange(50))
    for a, b in zip(old.head(latent), trained.head(latent), strict=True):
        assert torch.equal(a, b)
    # edits undone give back the unedited forward, bit for bit
    old.head.drop([1])
    old.head.fix_slot(0, 0, 2)
    old.head.pin(3, old.head.prototypes[3].clone())  # pinned where it is: clear_edits leaves it there
    old.head.clear_edits()
    assert torch.equal(old.head(latent)[0], trained.head(latent)[0])


def _hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()
    }


def test_the_edit_command_writes_a_new_run_and_leaves_the_original_alone(run, dataset, teacher, tmp_path, capsys):
    original = _hashes(run)
    np.save(tmp_path / "obs.npy", dataset.rows([40], [keys.OBSERVATION])[keys.OBSERVATION][0].numpy())
    new = tmp_path / "edited"
    args = ["edit", str(run), "--drop", "3", "--pin", "5=12", "--pin-nearest", f"2={tmp_path / 'obs.npy'}"]
    args += ["--fix", "1:0=4", "--epochs", "2", "--eval-episodes", "2", "--out", str(new)]
    assert main(args) == 0
    assert sorted(p.name for p in new.iterdir() if not p.name.startswith(".")) == [
        "edit.json",
        "run.json",
        "student.pt",
    ]
    record = json.loads((new / "edit.json").read_text())
    assert record["edits"]["dropped"] == [3] and record["edits"]["pinned"] == {"2": 40, "5": 12}
    assert record["edits"]["fixed"] == {"1:0": 4} and record["refit"] == "weights" and record["episodes"] == 2
    assert (
        set(record["return"]) == {"original", "edited", "difference"}
        and "dataset_accuracy" in record["fidelity"]["edited"]
    )
    assert set(record["seconds"]) == {"edit", "compare"}
    run_json = json.loads((new / "run.json").read_text())
    assert run_json["student"] == "student.pt" and run_json["teacher"] == "demo"
    edited = StudentPolicy.load(new / "student.pt", teacher)
    assert (
        edited.head.edits()["dropped"] == [3]
        and edited.trained_on == StudentPolicy.load(run / "student.pt", teacher).trained_on
    )
    # refused, each in one line naming the fix: RUN itself, a folder that holds something, a run without a student
    bare = tmp_path / "bare"
    write_run(bare, teacher="demo", weights=None, data=dataset.path)
    for out, target, fix in (
        (run, run, "give a new folder"),
        (new, run, "--force"),
        (tmp_path / "x", bare, "protopool distill"),
    ):
        capsys.readouterr()
        assert main(["edit", str(target), "--drop", "1", "--eval-episodes", "0", "--out", str(out)]) == 1
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and fix in err, err
    moved = ["edit", str(run), "--drop", "1", "--refit", "weights+prototypes", "--eval-episodes", "0"]
    assert main([*moved, "--out", str(new), "--force"]) == 0
    record = json.loads((new / "edit.json").read_text())
    assert record["refit"] == "weights+prototypes" and record["epochs"] == PROTOTYPE_REFIT_EPOCHS
    assert (
        main(["edit", str(run), "--drop", "1", "--eval-episodes", "0", "--epochs", "1", "--out", str(new), "--force"])
        == 0
    )
    assert _hashes(run) == original


@pytest.mark.parametrize(
    "edit, fix",
    [
        ({"drop": [M]}, "give an index in [0, 8)"),
        ({"pin": {1: 10**6}}, "give a row in"),
        ({"pin": {-1: 3}}, "give an index in [0, 8)"),
        ({"fix": {(N, 0): 1}}, "give an action in [0, 4) and a slot in [0, 2)"),
        ({"fix": {(0, K): 1}}, "give an action in [0, 4) and a slot in [0, 2)"),
        ({"fix": {(0, 0): M}}, "give an index in [0, 8)"),
        ({"drop": list(range(M))}, "keep at least one"),
        ({"drop": [2], "fix": {(0, 0): 2}}, "fix the slot to a prototype that is kept"),
        ({"pin_nearest": {1: torch.zeros(3)}}, "give one observation of the student's env"),
        ({"refit": "everything"}, "refit one of weights, weights+assignment, weights+prototypes, none"),
        ({"epochs": 0}, "give epochs >= 1"),
        ({"refit": "weights+prototypes", "epochs": 1}, "give epochs >= 2"),
    ],
)
def test_a_bad_edit_is_one_line_naming_the_fix(trained, dataset, edit, fix):
    with pytest.raises(EditError) as err:
        edit_student(trained, dataset, **edit)
    message = str(err.value)
    assert "\n" not in message and fix in message, message


def test_a_student_or_dataset_that_does_not_fit_is_refused(trained, teacher, dataset, continuous_dataset):
    for student, data, fix in (
        (BCMLP(teacher), dataset, "edit a SharedPWNet"),
        (trained, continuous_dataset, "pass the dataset the student was distilled from"),
    ):
        with pytest.raises(EditError) as err:
            edit_student(student, data, drop=[0])
        assert "\n" not in str(err.value) and fix in str(err.value), str(err.value)
    trained.trained_on = "0123456789abcdef"  # distilled from another collection of the same teacher
    with pytest.raises(EditError, match="pass the dataset it was trained on"):
        edit_student(trained, dataset, drop=[0])


def test_a_student_on_chosen_states_keeps_its_prototypes_there(teacher, dataset, tmp_path):
    rows = [5, 60, 120, 180, 240, 300, 360, 420]
    student = from_states(teacher, dataset, rows, num_slots=K)
    projection = [p.clone() for p in student.head.projection.parameters()]
    weight = student.head.weight.clone()
    # the normal loop: pushes scheduled from epoch 0 would move movable prototypes; these are not
    config = DistillConfig(
        epochs=4, freeze_last=1, push=PushSchedule(start=0, every=1), gate=FidelityGate(enabled=False)
    )
    history = Distiller(student, dataset, config, logger=None, progress=False).fit()
    head = student.head
    assert torch.equal(head.prototypes, dataset.latents(rows)) and head.prototype_index.tolist() == rows
    assert not any(r["pushed"] for r in history)
    assert not torch.equal(head.weight, weight)  # W (and φ) learned around them
    assert any(not torch.equal(a, b) for a, b in zip(head.projection.parameters(), projection, strict=True))
    student.save(tmp_path / "chosen.pt")
    loaded = StudentPolicy.load(tmp_path / "chosen.pt", teacher).head
    assert torch.equal(loaded.prototypes, dataset.latents(rows)) and not loaded.train_prototypes
    with pytest.raises(EditError, match="give a row in"):
        from_states(teacher, dataset, [0, len(dataset)])
