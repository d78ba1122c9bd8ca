"""Online distillation (DAgger): labels, β = 1, resume in the middle of the rounds."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_protopool import DistillConfig, Distiller, PushSchedule, SharedPWNet, TeacherDataset, keys, make_env
from torchrl_protopool.cli import main as cli
from torchrl_protopool.training import OnlineConfig, OnlineDistiller
from torchrl_protopool.training import online as online_module


def _config():
    return DistillConfig(epochs=3, freeze_last=1, batch_size=64, push=PushSchedule(start=1))


def _distiller(teacher, dataset, out_dir, **online):
    defaults = {"rounds": 2, "frames_per_round": 200, "epochs_per_round": 1, "eval_episodes": 0, "keep": "last"}
    cfg = OnlineConfig(**{**defaults, **online})
    return OnlineDistiller(
        SharedPWNet(teacher, 6, 2),
        dataset,
        _config(),
        teacher=teacher,
        env_factory=lambda: make_env("LunarLander-v3"),
        online=cfg,
        out_dir=out_dir,
        logger=None,
        progress=False,
    )


def test_rounds_append_states_labelled_by_the_teacher(teacher, dataset, tmp_path):
    d = _distiller(teacher, dataset, tmp_path, eval_episodes=1)
    d.fit()
    rows = d.dataset.all_rows
    assert len(rows) == len(dataset) + 400
    assert torch.bincount(rows["source"]).tolist() == [len(dataset), 200, 200]
    new = rows[rows["source"] > 0].to_tensordict()
    relabelled = teacher.label(new.select("observation").clone())
    # the label is the teacher's output on that state
    assert torch.equal(relabelled[keys.TEACHER_ACTION], new[keys.TEACHER_ACTION])
    torch.testing.assert_close(relabelled[keys.TEACHER_LOGITS], new[keys.TEACHER_LOGITS])
    torch.testing.assert_close(relabelled["latent"], new["latent"])
    assert not torch.equal(new["action"], new[keys.TEACHER_ACTION])  # the student drove some of them
    latents = rows["latent"].as_subclass(torch.Tensor)
    head = d.student.head
    assert torch.equal(head.prototypes.detach(), latents[head.prototype_index])  # still real stored states
    assert [r["dataset_size"] for r in d.rounds] == [len(dataset) + 200, len(dataset) + 400]
    assert "accuracy" in d.rounds[0]["fidelity"] and json.loads((tmp_path / "online.json").read_text()) == d.rounds
    assert json.loads((tmp_path / "online.json").read_text())[1]["beta"] == pytest.approx(0.25)


def test_keep_best_leaves_the_round_that_agreed_most_on_its_own_states(teacher, dataset, tmp_path, monkeypatch):
    # the rounds' evaluations say round 0 agreed most: its student must be the one left
    agreements = iter([0.9, 0.5, 0.7])

    def evaluation(*args, **kwargs):
        return {"return_mean": 0.0, "return_se": None, "fidelity": {"accuracy": next(agreements), "states": 1}}

    monkeypatch.setattr(online_module, "run_episodes", evaluation)
    d = _distiller(teacher, dataset, tmp_path, eval_episodes=2, keep="best", rounds=3)
    states = []
    d.register_op(
        "post_round", lambda report: states.append({k: v.clone() for k, v in d.student.head.state_dict().items()})
    )
    d.fit()
    assert d.kept_round == 0
    assert any(not torch.equal(v, states[2][k]) for k, v in states[0].items())  # the rounds did change it
    for name, value in d.student.head.state_dict().items():
        assert torch.equal(value, states[0][name]), name
    with pytest.raises(ValueError, match="eval_episodes"):
        _distiller(teacher, dataset, None, keep="best")


def test_keep_retrain_trains_a_fresh_student_on_the_aggregate(teacher, dataset, tmp_path, monkeypatch):
    d = _distiller(teacher, dataset, tmp_path / "online", keep="retrain")
    d.fit()
    assert d.kept_round is None and len(d.retrain_history) == _config().epochs
    # the same schedule from scratch on the dataset the rounds left gives the same student
    aggregate = TeacherDataset.load(tmp_path / "online" / "online")
    assert len(aggregate) == len(dataset) + 400
    fresh = SharedPWNet(teacher, 6, 2)
    Distiller(fresh, aggregate, _config(), logger=None, progress=False).fit()
    for name, value in fresh.head.state_dict().items():
        assert torch.equal(value, d.student.head.state_dict()[name]), name

    # an interruption inside the final training resumes there, to the same student
    class StoppedAfterOneEpoch(Distiller):
        def fit(self, resume=True, until_epoch=None):
            return super().fit(resume, until_epoch=1)

    monkeypatch.setattr(online_module, "Distiller", StoppedAfterOneEpoch)
    _distiller(teacher, dataset, tmp_path / "cut", keep="retrain").fit()
    monkeypatch.undo()
    resumed = _distiller(teacher, dataset, tmp_path / "cut", keep="retrain")  # a new process
    resumed.fit()
    assert [h["epoch"] for h in resumed.retrain_history] == [0, 1, 2]
    for name, value in resumed.student.head.state_dict().items():
        assert torch.equal(value, d.student.head.state_dict()[name]), name


def test_beta_one_is_the_teacher_driving(teacher, dataset, tmp_path):
    d = _distiller(teacher, dataset, None, beta=1.0, beta_decay=1.0, rounds=1)
    d.fit()
    new = d.dataset.all_rows[len(dataset) :]
    assert torch.equal(new["action"], new[keys.TEACHER_ACTION])  # every executed action is the teacher's


def test_resume_in_the_middle_of_the_rounds(teacher, dataset, tmp_path):
    whole = _distiller(teacher, dataset, tmp_path / "a")
    whole.fit()
    _distiller(teacher, dataset, tmp_path / "b").fit(until_round=1)
    resumed = _distiller(teacher, dataset, tmp_path / "b")  # a new process
    resumed.fit()
    assert [r["dataset_size"] for r in resumed.rounds] == [r["dataset_size"] for r in whole.rounds]
    ours, theirs = whole.student.head.state_dict(), resumed.student.head.state_dict()
    for name, value in ours.items():
        assert torch.equal(value, theirs[name]), name
    assert torch.equal(resumed.dataset.all_rows["latent"], whole.dataset.all_rows["latent"])
    with pytest.raises(ValueError, match="one seed"):
        OnlineDistiller(
            SharedPWNet(teacher, 6, 2), dataset, _config(), teacher=teacher, env_factory=make_env, seeds=[0, 1]
        )


def test_cli_online(teacher, dataset, tmp_path):
    args = ["distill", "--data", str(dataset.path), "--out", str(tmp_path), "--epochs", "2", "--freeze-last", "1"]
    args += ["--eval-episodes", "1", "--max-eval-episodes", "1"]
    assert cli([*args, "--online", "1", "--online-frames", "100"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["online"][0]["dataset_size"] == len(dataset) + 100
    # the default keeps, of the rounds' students and a fresh one trained on the aggregate, the most faithful
    kept = metrics["online_kept"]
    assert kept["keep"] == "faithful" and kept["retrain_epochs"] == 2
    assert kept["round"] is None or kept["selection"]["kept"] == f"round {kept['round']}"


def test_a_non_writing_rank_writes_nothing(dataset, teacher, tmp_path):
    """Under torchrun every rank trains; only rank 0 (``writer``) writes files."""
    env_factory = lambda: make_env("LunarLander-v3")  # noqa: E731
    online = OnlineConfig(rounds=1, frames_per_round=100, epochs_per_round=1, eval_episodes=1, keep="last")
    d = OnlineDistiller(
        SharedPWNet(teacher, 6, 2),
        dataset,
        _config(),
        teacher=teacher,
        env_factory=env_factory,
        online=online,
        out_dir=tmp_path / "rank1",
        logger=None,
        progress=False,
    )
    d.distiller.writer = False  # what world() gives a rank other than 0
    d.fit()
    assert len(d.rounds) == 1 and not (tmp_path / "rank1").exists()


def _held_out_score(d, state):
    """A candidate's accuracy on the held-out visited rows, computed here from scratch."""
    student = SharedPWNet(d.teacher, 6, 2)
    student.head.load_state_dict(state)
    rows = d.dataset.rows(d.visited_val_rows, ["latent", keys.TEACHER_ACTION])
    with torch.no_grad():
        action = student.eval().act_from_latent(rows.select("latent")).get(keys.ACTION)
    return (action.argmax(-1) == rows.get(keys.TEACHER_ACTION).argmax(-1)).float().mean().item()


def test_keep_faithful_keeps_the_most_faithful_on_held_out_visited_states(teacher, dataset, tmp_path, monkeypatch):
    # rigged: the retrained student and round 0's answer with constant logits; round 1's must be kept
    class RiggedRetrain(Distiller):
        def fit(self, resume=True, until_epoch=None):
            history = super().fit(resume, until_epoch)
            with torch.no_grad():
                self.student.head.weight.zero_()
            return history

    monkeypatch.setattr(online_module, "Distiller", RiggedRetrain)
    d = _distiller(teacher, dataset, tmp_path, keep="faithful", frames_per_round=400, val_fraction=0.3)

    def rigged_round(report):
        if report["round"] == 0:
            d.round_heads[0]["weight"].zero_()

    d.register_op("post_round", rigged_round)
    d.fit()
    held = d.visited_val_rows
    assert len(held) and (held >= len(dataset)).all()  # visited states, from the rounds
    assert not torch.isin(held, d.train_rows).any() and not torch.isin(d.student.head.prototype_index, held).any()
    scores = {"round 0": d.round_heads[0], "round 1": d.round_heads[1]}
    scores = {name: _held_out_score(d, state) for name, state in scores.items()}
    assert d.selection["fidelity"]["round 0"] == pytest.approx(scores["round 0"])
    assert d.selection["fidelity"]["round 1"] == pytest.approx(scores["round 1"])
    assert scores["round 1"] > scores["round 0"] + 0.1 and scores["round 1"] > d.selection["fidelity"]["retrain"] + 0.1
    assert d.selection["kept"] == "round 1" and d.kept_round == 1 and d.selection["states"] == len(held)
    for name, value in d.student.head.state_dict().items():
        assert torch.equal(value, d.round_heads[1][name]), name
    assert json.loads((tmp_path / "online.json").read_text())[1]["held_out"]["accuracy"] == pytest.approx(
        scores["round 1"]
    )
    assert json.loads((tmp_path / "online_kept.json").read_text())["kept"] == "round 1"
    with pytest.raises(ValueError, match="val_fraction"):
        _distiller(teacher, dataset, None, keep="faithful", val_fraction=0.0)


def test_keep_faithful_resumes_in_the_middle_of_the_rounds(teacher, dataset, tmp_path):
    whole = _distiller(teacher, dataset, tmp_path / "a", keep="faithful", frames_per_round=400)
    whole.fit()
    _distiller(teacher, dataset, tmp_path / "b", keep="faithful", frames_per_round=400).fit(until_round=1)
    resumed = _distiller(teacher, dataset, tmp_path / "b", keep="faithful", frames_per_round=400)  # a new process
    resumed.fit()
    assert torch.equal(resumed.visited_val_rows, whole.visited_val_rows) and len(whole.visited_val_rows)
    assert resumed.selection == whole.selection
    for name, value in whole.student.head.state_dict().items():
        assert torch.equal(value, resumed.student.head.state_dict()[name]), name


def test_the_retrained_student_trains_where_and_as_the_rounds_did(teacher, dataset, tmp_path, monkeypatch):
    """keep="retrain": the fresh student's Distiller gets the device, the in-memory choice and
    compile of the online one (a GPU run must not retrain on another device)."""
    seen = []

    class Recording(Distiller):
        def __init__(self, *args, **kwargs):
            seen.append({k: kwargs.get(k) for k in ("device", "in_memory", "compile")})
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(online_module, "Distiller", Recording)
    d = OnlineDistiller(
        SharedPWNet(teacher, 6, 2),
        dataset,
        _config(),
        teacher=teacher,
        env_factory=lambda: make_env("LunarLander-v3"),
        online=OnlineConfig(rounds=1, frames_per_round=100, epochs_per_round=1, eval_episodes=0, keep="retrain"),
        out_dir=tmp_path,
        logger=None,
        progress=False,
        device="cpu",
        in_memory=False,
    )
    d.fit()
    # the offline run's, then the retrain's (the keywords resolved from it)
    assert seen[1:] == [{"device": d.device, "in_memory": False, "compile": False}]
