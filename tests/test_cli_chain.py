"""The run-folder contract: collect → distill → evaluate → explain with no path flags."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from torchrl.envs import ExplorationType

from torchrl_protopool.cli import build_parser, main
from torchrl_protopool.cli.commands import exploration_kwargs
from torchrl_protopool.runs import RunError, find_data, read_run, write_run
from torchrl_protopool.training import DistillConfig, Distiller, OnlineConfig, SizeSearchConfig

TINY = ["--epochs", "2", "--freeze-last", "1", "--push-start", "1", "--prototypes", "4", "--slots", "1"]


def test_chain_without_path_flags(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the commands' defaults: runs/collect, runs/distill, runs/evaluate
    assert main(["collect", "--episodes", "1"]) == 0
    assert json.loads(Path("runs/collect/run.json").read_text()) == {"teacher": "demo", "weights": None, "data": "data"}
    assert main(["distill", *TINY, "--eval-episodes", "1", "--max-eval-episodes", "1"]) == 0
    distill = json.loads(Path("runs/distill/run.json").read_text())
    # both inside the project (the working directory): relative, so that the project can move
    assert distill == {"teacher": "demo", "weights": None, "data": "../collect/data", "student": "student.pt"}
    assert main(["evaluate", "--eval-episodes", "1"]) == 0
    assert json.loads(Path("runs/evaluate/metrics.json").read_text())["student"]["episodes"] == 1
    assert read_run("runs/evaluate")["student"] == (tmp_path / "runs/distill/student.pt").resolve()
    assert main(["explain", "runs/distill", "--steps", "20"]) == 0
    assert Path("runs/distill/report/index.html").is_file()


def test_missing_run_json_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "torchrl_protopool.cli", "explain", str(tmp_path / "nowhere")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "run.json" in lines[0]
    assert "protopool distill" in lines[0] and "Traceback" not in proc.stderr


def test_run_json_naming_a_missing_student(tmp_path, capsys):
    write_run(tmp_path, teacher="demo", weights=None, data=tmp_path / "data", student=tmp_path / "student.pt")
    assert main(["evaluate", "--run", str(tmp_path), "--out", str(tmp_path / "e")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "student.pt" in err and "protopool distill" in err and "\n" not in err
    with pytest.raises(RunError):  # --debug: the exception itself, with its traceback
        main(["--debug", "evaluate", "--run", str(tmp_path), "--out", str(tmp_path / "e")])


def test_run_paths_resolve_from_the_folder(tmp_path):
    run = tmp_path / "run"
    write_run(run, teacher=tmp_path / "t" / "teacher.pt", weights=None, data=run / "data", student=run / "s.pt")
    stored = json.loads((run / "run.json").read_text())
    assert stored["data"] == "data" and stored["teacher"] == str((tmp_path / "t" / "teacher.pt").resolve())
    moved = tmp_path / "moved"
    run.rename(moved)  # paths inside the folder move with it
    back = read_run(moved)
    assert back["data"] == moved.resolve() / "data" and back["student"] == moved.resolve() / "s.pt"
    with pytest.raises(RunError, match="collect"):
        find_data(tmp_path / "empty")


def test_a_moved_project_still_chains(tmp_path, monkeypatch):
    """A run folder names a dataset of a sibling folder of the same project relatively
    (``../collect/data``), so that the whole project can move."""
    project = tmp_path / "project"
    monkeypatch.chdir(tmp_path)
    write_run(project / "distill", data=project / "collect" / "data", student=project / "distill" / "student.pt")
    assert json.loads((project / "distill" / "run.json").read_text())["data"] == "../collect/data"
    moved = tmp_path / "elsewhere"
    project.rename(moved)
    assert read_run(moved / "distill")["data"] == moved.resolve() / "collect" / "data"


def test_ctrl_c_prints_how_to_resume_and_exits_130(tmp_path, monkeypatch, capsys):
    data = tmp_path / "c"
    assert main(["collect", "--episodes", "1", "--out", str(data)]) == 0
    run_epoch = Distiller.run_epoch

    def interrupted(self):
        if self.epoch == 1:
            raise KeyboardInterrupt
        return run_epoch(self)

    monkeypatch.setattr(Distiller, "run_epoch", interrupted)
    args = ["distill", "--data", str(data), "--out", str(tmp_path / "d"), *TINY, "--eval-episodes", "0"]
    capsys.readouterr()
    assert main(args) == 130
    err = capsys.readouterr().err.replace("\r", "\n").strip()  # after the progress bar, one line
    assert err.splitlines()[-1].startswith("interrupted: run the same command again to resume")
    assert "Traceback" not in err and err.count("interrupted") == 1
    trained = []
    monkeypatch.setattr(Distiller, "run_epoch", lambda self: trained.append(self.epoch) or run_epoch(self))
    assert main(args) == 0
    assert trained == [1]  # the rerun resumed at the interrupted epoch
    history = json.loads((tmp_path / "d" / "history.json").read_text())
    assert [h["epoch"] for h in history] == [0, 1]


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        ([], {"exploration_type": ExplorationType.DETERMINISTIC}),
        (["--exploration", "random"], {"exploration_type": ExplorationType.RANDOM}),
        (["--epsilon", "0.05"], {"exploration_type": ExplorationType.DETERMINISTIC, "epsilon": 0.05}),
    ],
)
def test_exploration_flags(flags, expected):
    assert exploration_kwargs(build_parser().parse_args(["collect", *flags])) == expected


def test_online_rounds_plot(tmp_path):
    data = tmp_path / "c"
    assert main(["collect", "--episodes", "1", "--out", str(data), "--epsilon", "0.1"]) == 0
    out = tmp_path / "d"
    online = ["--online", "1", "--online-frames", "50", "--online-eval-episodes", "1", "--keep", "last"]
    assert main(["distill", "--data", str(data), "--out", str(out), *TINY, *online, "--eval-episodes", "0"]) == 0
    assert (out / "online_returns.png").is_file()


@pytest.mark.parametrize(
    "flags",
    [
        ["distill", "--epochs", "0"],
        ["distill", "--batch-size", "0"],
        ["distill", "--lr", "-1"],
        ["distill", "--val-fraction", "1.5"],
        ["distill", "--prototypes", "2.5"],
        ["distill", "--beta", "1.5"],
        ["distill", "--beta", "-0.1"],
        ["distill", "--online-eval-episodes", "-1"],
        ["collect", "--epsilon", "2"],
        ["collect", "--exploration", "sample"],  # the spelling of an unreleased version
    ],
)
def test_bad_numbers_stop_at_the_parser(flags, capsys):
    with pytest.raises(SystemExit) as stop:
        main(flags)
    assert stop.value.code == 2 and f"argument {flags[1]}" in capsys.readouterr().err


def test_the_parser_takes_its_defaults_from_the_config_dataclasses():
    distill = build_parser().parse_args(["distill"])
    cfg, sizing, online = DistillConfig(), SizeSearchConfig(), OnlineConfig()
    assert (distill.epochs, distill.batch_size, distill.lr, distill.freeze_last) == (
        cfg.epochs, cfg.batch_size, cfg.lr, cfg.freeze_last
    )  # fmt: skip
    assert (distill.push_start, distill.push_every, distill.val_fraction) == (
        cfg.push.start, cfg.push.every, cfg.val_fraction
    )  # fmt: skip
    assert (distill.max_prototypes, distill.search_epochs) == (sizing.max_prototypes, sizing.epochs)
    assert (distill.online_frames, distill.beta, distill.keep, distill.online_eval_episodes) == (
        online.frames_per_round, online.beta, online.keep, online.eval_episodes
    )  # fmt: skip
    assert build_parser().parse_args(["distill", "--beta", "1"]).beta == 1.0  # the teacher always drives


def test_explaining_a_student_with_another_runs_dataset_says_so(tmp_path, capsys):
    for name, seed in (("a", "0"), ("b", "1")):
        assert main(["collect", "--episodes", "1", "--seed", seed, "--out", str(tmp_path / f"c{name}")]) == 0
    distill = ["--epochs", "2", "--freeze-last", "1", "--prototypes", "4", "--slots", "1", "--eval-episodes", "0"]
    assert main(["distill", "--data", str(tmp_path / "ca"), "--out", str(tmp_path / "d"), *distill]) == 0
    capsys.readouterr()
    assert main(["explain", str(tmp_path / "d"), "--data", str(tmp_path / "cb" / "data"), "--steps", "5"]) == 1
    assert "distilled from another dataset" in capsys.readouterr().err


def test_an_output_path_that_is_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "taken").write_text("not a folder")
    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "taken")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


def test_distill_says_a_short_student_once_in_one_line(tmp_path):
    """The closed-loop verdict and its warning, once each, as the command's own lines: no
    Python warning with the library's file and source line beside them."""
    data = tmp_path / "c"
    assert main(["collect", "--episodes", "2", "--out", str(data)]) == 0
    cmd = [sys.executable, "-m", "torchrl_protopool.cli", "distill", "--data", str(data), "--out", str(tmp_path / "d")]
    proc = subprocess.run([*cmd, *TINY, "--eval-episodes", "4", "--max-eval-episodes", "4"], capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not json.loads((tmp_path / "d" / "metrics.json").read_text())["closed_loop_gate"]["passed"]
    lines = proc.stderr.replace("\r", "\n").splitlines()
    warned = [line for line in lines if "beyond the 10% allowed" in line]
    assert len(warned) == 1 and warned[0].startswith("warning: in the env the student returned")
    assert "LowFidelityWarning" not in proc.stderr and "distill_run(" not in proc.stderr


def test_the_package_warnings_show_as_one_line_on_the_command_line():
    from torchrl_protopool.cli import _one_line_warnings
    from torchrl_protopool.training import LowFidelityWarning

    with _one_line_warnings():
        ours = warnings.formatwarning(LowFidelityWarning("too  few\nslots"), LowFidelityWarning, "gate.py", 9)
        theirs = warnings.formatwarning(UserWarning("x"), UserWarning, "other.py", 3)
    assert ours == "warning: too few slots\n" and "other.py:3" in theirs
    assert "gate.py" in warnings.formatwarning(LowFidelityWarning("y"), LowFidelityWarning, "gate.py", 9)  # restored
