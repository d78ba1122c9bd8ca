"""One writer per run folder: a second process stops at once, naming the first."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from torchrl_protopool.cli import main
from torchrl_protopool.locking import RunLockedError, run_lock

HOLD = (
    "import sys, time; from torchrl_protopool.locking import run_lock\n"
    "with run_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)\n"
)


def _holder(folder):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_and_a_killed_one_leaves_no_lock(tmp_path, capsys):
    proc = _holder(tmp_path / "run")
    try:
        with pytest.raises(RunLockedError, match=f"process {proc.pid}"), run_lock(tmp_path / "run"):
            pass
        # the CLI says it in one line, before doing any work
        assert main(["distill", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"being written by process {proc.pid}" in err
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    time.sleep(0.1)
    with run_lock(tmp_path / "run"), run_lock(tmp_path / "run"):  # free again; nested in one process
        pass
