"""The protopool CLI, end to end on a tiny budget."""

from __future__ import annotations

import json

import pytest

from torchrl_protopool import TeacherDataset
from torchrl_protopool.cli import main
from torchrl_protopool.demo import DemoConfig, run_demo
from torchrl_protopool.training import ClosedLoopGate, DistillConfig


@pytest.mark.parametrize("command", ["train-teacher", "collect", "distill", "evaluate", "demo", "explain"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    assert "--out" in capsys.readouterr().out


def test_collect_distill_evaluate(tmp_path):
    data = tmp_path / "c"
    assert main(["collect", "--episodes", "2", "--out", str(data)]) == 0
    assert json.loads((data / "metrics.json").read_text())["teacher"]["episodes"] == 2
    # the envs step together (one per episode at most), with frames too
    assert TeacherDataset.load(data / "data").meta["num_envs"] == 2
    framed = tmp_path / "f"
    assert main(["collect", "--episodes", "2", "--frame-size", "20x30", "--out", str(framed)]) == 0
    assert TeacherDataset.load(framed / "data").meta["num_envs"] == 2
    student = tmp_path / "d"
    args = ["distill", "--data", str(data / "data"), "--out", str(student), "--epochs", "3", "--freeze-last", "1"]
    assert main([*args, "--push-start", "1", "--eval-episodes", "2", "--max-eval-episodes", "2"]) == 0
    metrics = json.loads((student / "metrics.json").read_text())
    for key in ("return_mean", "return_se"):
        assert key in metrics["teacher"] and key in metrics["student"]
    assert "accuracy" in metrics["student"]["fidelity"]
    ev = tmp_path / "e"
    assert main(["evaluate", "--student", str(student / "student.pt"), "--eval-episodes", "2", "--out", str(ev)]) == 0
    assert json.loads((ev / "metrics.json").read_text())["student"]["episodes"] == 2


def test_demo_pipeline_tiny(tmp_path):
    cfg = DemoConfig(episodes=2, eval_episodes=2, distill=DistillConfig(epochs=3, freeze_last=1, batch_size=64),
                     closed_loop=ClosedLoopGate(max_episodes=2))  # fmt: skip
    metrics = run_demo(tmp_path, cfg, progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["student"]["episodes"] == 2 and saved["dataset"]["episodes"] == 2
    assert metrics["distill"]["epochs"] == 3
    assert (tmp_path / "student.pt").exists()  # where `protopool distill` writes it: one workflow
    # the demo ends with its explanation report, the gallery showing the frames stored at collection
    assert (
        metrics["report"] == str(tmp_path / "report" / "index.html") and (tmp_path / "report" / "gallery.png").exists()
    )
    run = json.loads((tmp_path / "run.json").read_text())
    assert run == {"teacher": "demo", "weights": None, "data": "data", "student": "student.pt"}
    assert TeacherDataset.load(tmp_path / "data").all_rows["frame"].shape[1:] == (80, 120, 3)
