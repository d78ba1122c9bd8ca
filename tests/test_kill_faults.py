"""A real ``kill -9`` in the middle of each long command, then the same command again.

Each test starts ``protopool ...`` as its own process, waits for a sign that the work is under
way (a checkpoint, a round's report, the first file of a report, the folder a replacement
dataset is built in), sends SIGKILL, checks what the kill left on disk, and runs the same
command again (in this process, so that the test can also see what the rerun did).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from torchrl_protopool import TeacherDataset
from torchrl_protopool.checkpoint import load_checkpoint
from torchrl_protopool.cli import main
from torchrl_protopool.locking import run_lock
from torchrl_protopool.teachers import ppo
from torchrl_protopool.training import Distiller, OnlineDistiller

#: how long a command may take to show its sign of progress (a loaded 2-core machine)
PROGRESS_TIMEOUT_S = 120.0
ROUND = 300  # states per online round
TINY_DISTILL = ["--epochs", "2", "--freeze-last", "1", "--push-start", "1", "--prototypes", "4", "--slots", "1"]


def _start(args: list[str], log: Path) -> subprocess.Popen:
    """``protopool ARGS`` in a process of its own, its output into ``log``."""
    with log.open("w") as out:  # the child keeps its own descriptor
        command = [sys.executable, "-m", "torchrl_protopool.cli", *args]
        return subprocess.Popen(
            command, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"}
        )


def _kill_when(proc: subprocess.Popen, ready: Callable[[], bool], what: str, log: Path) -> None:
    """SIGKILL ``proc`` as soon as ``ready()`` holds (polled), failing if it ends first or never gets there."""
    deadline = time.monotonic() + PROGRESS_TIMEOUT_S
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"the command ended (status {proc.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            pytest.fail(f"no sign of {what} within {PROGRESS_TIMEOUT_S:.0f} s:\n{log.read_text()[-3000:]}")
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL


def _free(folder: Path) -> None:
    """The killed writer left no lock: another writer gets the folder at once."""
    with run_lock(folder):
        pass


def _temporaries(folder: Path) -> list[Path]:
    """Half-written files and folders a write goes through before its rename."""
    return [p for p in folder.rglob("*") if ".tmp" in p.name or p.name.startswith((".buffer-", ".meta-", ".scratch"))]


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    """A run folder of ``protopool collect``: two episodes of the bundled teacher."""
    out = tmp_path_factory.mktemp("collect")
    assert main(["collect", "--episodes", "2", "--seed", "3", "--out", str(out)]) == 0
    return out


# ---- train-teacher --------------------------------------------------------------------------------------------------


def _steps_logged(out: Path) -> list[int]:
    log = next((out / "logs").rglob("loss_objective.csv"))
    return [int(line.split(",")[0]) for line in log.read_text().splitlines()]


def test_train_teacher_resumes_from_its_checkpoint_after_kill(tmp_path, monkeypatch):
    out = tmp_path / "teacher"
    batch, batches = 256, 6
    args = ["train-teacher", "--frames", str(batch * batches), "--frames-per-batch", str(batch), "--num-envs", "2"]
    args += ["--checkpoint-every", "2", "--eval-episodes", "1", "--out", str(out)]
    proc = _start(args, tmp_path / "killed.log")
    _kill_when(proc, (out / "checkpoint.pt").exists, "a checkpoint", tmp_path / "killed.log")
    _free(out)
    # what the kill left: whole files (their digests check), the batches done so far
    done = load_checkpoint(out / "checkpoint.pt", "ppo_trainer").state["batch"]
    assert done in (2, 4), "killed after the last batch: the test did not interrupt the training"
    load_checkpoint(out / "teacher.pt", "teacher")
    logged = _steps_logged(out)
    updates = []
    update = ppo._ppo_update
    monkeypatch.setattr(ppo, "_ppo_update", lambda run, data: updates.append(1) or update(run, data))
    assert main(args) == 0
    # the rerun trained only the batches after the checkpoint: it did not start over
    assert len(updates) == batches - done
    assert _steps_logged(out)[len(logged) :] == [batch * (i + 1) for i in range(done, batches)]
    assert load_checkpoint(out / "checkpoint.pt", "ppo_trainer").state["batch"] == batches
    assert json.loads((out / "train_summary.json").read_text())["frames"] == batch * batches
    assert json.loads((out / "metrics.json").read_text())["teacher"]["episodes"] == 1
    assert not _temporaries(out)
    # Not compared with an uninterrupted run's weights: a resumed PPO run cannot repeat one bit
    # for bit. Its envs restart their episodes (a gym env's state is not saved), it draws from a
    # new random stream (seed + batch: the one it stopped in is lost) and Adam's moments come back
    # from bfloat16 (see _compact_optimizer_state); what is exact is where it resumes.


def test_train_teacher_killed_between_its_two_files_leaves_no_checkpoint_without_teacher(tmp_path, monkeypatch):
    """A save writes two files: killed after the first, the folder must still hold a teacher for
    every checkpoint (the kill above lands there only by chance; here it is placed)."""
    out = tmp_path / "teacher"
    args = ["train-teacher", "--frames", "512", "--frames-per-batch", "256", "--num-envs", "2"]
    args += ["--checkpoint-every", "1", "--eval-episodes", "1", "--out", str(out)]
    save, saved = ppo.save_checkpoint, []

    def killed_after_one_file(*a, **kw) -> None:
        if saved:
            raise KeyboardInterrupt  # nothing on the way out writes: the files are those of a kill
        saved.append(save(*a, **kw))

    monkeypatch.setattr(ppo, "save_checkpoint", killed_after_one_file)
    assert main(args) == 130  # Ctrl-C: one line, the files as a kill leaves them
    monkeypatch.undo()
    assert (out / "teacher.pt").exists() and not (out / "checkpoint.pt").exists()
    load_checkpoint(out / "teacher.pt", "teacher")
    assert main(args) == 0  # no checkpoint to resume from: trained from the start
    assert load_checkpoint(out / "checkpoint.pt", "ppo_trainer").state["batch"] == 2


# ---- distill --online -----------------------------------------------------------------------------------------------


def _online_args(collected: Path, out: Path) -> list[str]:
    online = ["--online", "2", "--online-frames", str(ROUND), "--online-eval-episodes", "0", "--keep", "last"]
    return ["distill", "--data", str(collected), *TINY_DISTILL, *online, "--eval-episodes", "0", "--out", str(out)]


@pytest.fixture(scope="module")
def whole_online(collected, tmp_path_factory) -> Path:
    """The run folder of the online distillation below, never interrupted."""
    out = tmp_path_factory.mktemp("whole") / "online"
    assert main(_online_args(collected, out)) == 0
    return out


def _same_online_run(out: Path, whole: Path, offline_rows: int) -> None:
    """``out`` holds what the uninterrupted run ``whole`` does: the rounds' reports, the grown
    dataset (each round's states once), the student."""
    assert json.loads((out / "online.json").read_text()) == json.loads((whole / "online.json").read_text())
    ours, theirs = TeacherDataset.load(out / "online"), TeacherDataset.load(whole / "online")
    assert len(ours) == offline_rows + 2 * ROUND
    assert ours.all_rows["source"].bincount().tolist() == [offline_rows, ROUND, ROUND]
    assert torch.equal(ours.all_rows["latent"], theirs.all_rows["latent"])
    a = load_checkpoint(out / "student.pt", "student").state["head"]
    b = load_checkpoint(whole / "student.pt", "student").state["head"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not _temporaries(out)


def _round_checkpointed(out: Path) -> bool:
    """A round wrote its report, then the checkpoint that counts it (the last file of a round)."""
    try:
        return (out / "checkpoint.pt").stat().st_mtime_ns >= (out / "online.json").stat().st_mtime_ns
    except FileNotFoundError:
        return False


def test_online_round_resumes_at_the_killed_round(collected, whole_online, tmp_path, monkeypatch):
    out = tmp_path / "online"
    args = _online_args(collected, out)
    proc = _start(args, tmp_path / "killed.log")
    _kill_when(proc, lambda: _round_checkpointed(out), "a finished round", tmp_path / "killed.log")
    _free(out)
    assert len(load_checkpoint(out / "checkpoint.pt", "distiller").state["online"]["rounds"]) == 1, "killed too late"
    first = json.loads((out / "online.json").read_text())
    rounds = []
    one_round = OnlineDistiller.play_round
    monkeypatch.setattr(OnlineDistiller, "play_round", lambda self, r: rounds.append(r) or one_round(self, r))
    assert main(args) == 0
    assert rounds == [1]  # round 0 was kept, not trained again
    resumed = json.loads((out / "online.json").read_text())
    assert [r["round"] for r in resumed] == [0, 1] and resumed[0] == first[0]
    _same_online_run(out, whole_online, len(TeacherDataset.load(collected / "data")))


def test_online_kill_between_the_snapshot_and_the_checkpoint(collected, whole_online, tmp_path, monkeypatch):
    """A round saves the grown dataset before the checkpoint that counts the round: killed
    between the two, the rerun must drop the uncounted rows, not append the round again."""
    out = tmp_path / "online"
    save = Distiller.save_checkpoint

    def killed_at_round_1(self) -> None:
        if len(self.state_dict().get("online", {}).get("rounds", [])) == 2:
            raise KeyboardInterrupt  # nothing on the way out writes: the files are those of a kill
        save(self)

    monkeypatch.setattr(Distiller, "save_checkpoint", killed_at_round_1)
    assert main(_online_args(collected, out)) == 130
    monkeypatch.undo()
    offline_rows = len(TeacherDataset.load(collected / "data"))
    assert len(TeacherDataset.load(out / "online")) == offline_rows + 2 * ROUND  # round 1's rows, not yet counted
    assert len(load_checkpoint(out / "checkpoint.pt", "distiller").state["online"]["rounds"]) == 1
    assert main(_online_args(collected, out)) == 0
    _same_online_run(out, whole_online, offline_rows)


# ---- explain --------------------------------------------------------------------------------------------------------


@pytest.fixture
def distilled(collected, tmp_path) -> Path:
    """A run folder of ``protopool distill`` on the collected dataset (a few epochs)."""
    out = tmp_path / "distill"
    assert main(["distill", "--data", str(collected), *TINY_DISTILL, "--eval-episodes", "0", "--out", str(out)]) == 0
    return out


def _whole(file: Path) -> None:
    """``file`` is complete: it parses as what its name says."""
    from PIL import Image

    if file.suffix == ".json":
        json.loads(file.read_text())
    elif file.suffix == ".svg":
        assert file.read_text().rstrip().endswith("</svg>"), file
    else:
        with Image.open(file) as image:
            image.load()


def test_explain_killed_leaves_no_page_and_the_rerun_writes_a_whole_report(distilled, tmp_path):
    report = distilled / "report"
    report.mkdir()
    (report / "index.html").write_text("<html>an earlier report</html>")  # whose files the new run replaces
    args = ["explain", str(distilled), "--steps", "40"]
    proc = _start(args, tmp_path / "killed.log")
    _kill_when(proc, (report / "explanation.json").exists, "the report's first file", tmp_path / "killed.log")
    # no page presents the files of two runs (or half of them) as a report; what is there is whole
    assert not (report / "index.html").exists()
    written = [f for f in report.iterdir() if f not in _temporaries(report)]
    assert report / "explanation.json" in written
    for file in written:
        _whole(file)
    assert main(args) == 0
    page = (report / "index.html").read_text()
    assert "an earlier report" not in page and page.rstrip().endswith("</body></html>")
    shown = re.findall(r'src="([^"]+)"', page)
    assert {"assignment.png", "gallery.png", "timeline.png", "episode.gif", "decision0.png"} <= set(shown)
    for name in shown:
        _whole(report / name)
    steps = int(re.search(r"An evaluation episode \((\d+) steps\)", page).group(1))
    assert len(json.loads((report / "explanation.json").read_text())["states"]["action"]) == steps
    assert json.loads((report / "interpretability.json").read_text())["usage"]
    assert not _temporaries(report)


# ---- collect --overwrite --------------------------------------------------------------------------------------------


def _old_dataset(out: Path) -> tuple[str, torch.Tensor]:
    """A one-episode dataset in ``out``: its meta.json and latents, to compare with later."""
    assert main(["collect", "--episodes", "1", "--seed", "0", "--out", str(out)]) == 0
    return (out / "data" / "meta.json").read_text(), TeacherDataset.load(out / "data").all_rows["latent"].clone()


def _still_old(out: Path, old: tuple[str, torch.Tensor], capsys) -> None:
    """The dataset in ``out`` is the old one, whole: it loads, and ``protopool verify`` passes."""
    assert (out / "data" / "meta.json").read_text() == old[0]
    assert torch.equal(TeacherDataset.load(out / "data").all_rows["latent"], old[1])
    capsys.readouterr()
    assert main(["verify", str(out / "data")]) == 0
    assert (
        capsys.readouterr()
        .out.strip()
        .endswith(f"ok: {len(old[1])} rows, {len(json.loads(old[0])['files'])} files verified")
    )


def _replaced(out: Path, args: list[str]) -> None:
    """The same command again replaces the dataset and leaves nothing of the killed one."""
    assert main(args) == 0
    assert TeacherDataset.load(out / "data", verify=True).meta["episodes"] == 2
    assert sorted(p.name for p in (out / "data").iterdir()) == ["buffer", "meta.json"]
    assert not _temporaries(out)


def _overwrite_args(out: Path) -> list[str]:
    return ["collect", "--episodes", "2", "--seed", "1", "--overwrite", "--out", str(out)]


KILLED_AT_THE_SWAP = """
import os, signal, sys
from torchrl_protopool.data import teacher_dataset
# the new rows are written whole beside the old ones: killed just before they take their place
teacher_dataset._swap_in = lambda new, target: os.kill(os.getpid(), signal.SIGKILL)
from torchrl_protopool.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_collect_overwrite_killed_keeps_the_old_dataset(tmp_path, capsys):
    out = tmp_path / "collect"
    old = _old_dataset(out)
    args = _overwrite_args(out)
    proc = _start(args, tmp_path / "killed.log")
    _kill_when(proc, (out / "data" / ".scratch").exists, "the new dataset's scratch folder", tmp_path / "killed.log")
    _free(out)
    _still_old(out, old, capsys)
    # killed again, in the save: the new rows written whole beside the old ones, not yet swapped in
    killed = subprocess.run([sys.executable, "-c", KILLED_AT_THE_SWAP, *args], capture_output=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()[-3000:]
    assert list((out / "data").glob(".buffer-*")), "not killed in the save"
    _free(out)
    _still_old(out, old, capsys)
    _replaced(out, args)
