"""The run-folder contract: collect → distill → evaluate → explain with no path flags."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from torchrl.envs import ExplorationType

from torchrl_protopool.cli import _exploration_kwargs, build_parser, main
from torchrl_protopool.runs import RunError, find_data, read_run, write_run

TINY = ["--epochs", "2", "--freeze-last", "1", "--push-start", "1", "--prototypes", "4", "--slots", "1"]


def test_chain_without_path_flags(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the commands' defaults: runs/collect, runs/distill, runs/evaluate
    assert main(["collect", "--episodes", "1"]) == 0
    assert json.loads(Path("runs/collect/run.json").read_text()) == {"teacher": "demo", "weights": None, "data": "data"}
    assert main(["distill", *TINY, "--eval-episodes", "1"]) == 0
    distill = json.loads(Path("runs/distill/run.json").read_text())
    # the data lies outside the run folder: stored absolute; the student inside: relative
    assert distill == {
        "teacher": "demo",
        "weights": None,
        "data": str((tmp_path / "runs/collect/data").resolve()),
        "student": "student.pt",
    }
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


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        ([], {"exploration_type": ExplorationType.DETERMINISTIC}),
        (["--exploration", "random"], {"exploration_type": ExplorationType.RANDOM}),
        (["--epsilon", "0.05"], {"exploration_type": ExplorationType.DETERMINISTIC, "epsilon": 0.05}),
        # the values of earlier releases, for one more
        (["--exploration", "sample"], {"exploration_type": ExplorationType.RANDOM}),
        (["--exploration", "0.05"], {"exploration_type": ExplorationType.DETERMINISTIC, "epsilon": 0.05}),
    ],
)
def test_exploration_flags(flags, expected):
    assert _exploration_kwargs(build_parser().parse_args(["collect", *flags])) == expected


def test_online_rounds_plot(tmp_path):
    data = tmp_path / "c"
    assert main(["collect", "--episodes", "1", "--out", str(data), "--epsilon", "0.1"]) == 0
    out = tmp_path / "d"
    online = ["--online", "1", "--online-frames", "50", "--online-eval-episodes", "1", "--keep", "last"]
    assert main(["distill", "--data", str(data), "--out", str(out), *TINY, *online, "--eval-episodes", "0"]) == 0
    assert (out / "online_returns.png").is_file()


@pytest.mark.parametrize(
    "flags",
    [["--epochs", "0"], ["--batch-size", "0"], ["--lr", "-1"], ["--val-fraction", "1.5"], ["--prototypes", "2.5"]],
)
def test_bad_numbers_stop_at_the_parser(flags, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["distill", *flags])
    assert stop.value.code == 2 and f"argument {flags[0]}" in capsys.readouterr().err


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
