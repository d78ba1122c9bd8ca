"""Teacher collection on a local Ray cluster (127.0.0.1, started and stopped here)."""

from __future__ import annotations

import functools
import importlib.util
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_protopool import TeacherDataset, collect_teacher_dataset, make_env

if importlib.util.find_spec("ray") is None:
    pytest.skip("ray is not installed", allow_module_level=True)
RAY = str(Path(sys.executable).with_name("ray"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_cluster():
    if shutil.which(RAY) is None:
        pytest.skip("the ray command is not installed beside this python")
    env = dict(os.environ)  # with conftest's RAY_* settings: loopback only, no token
    port = _free_port()
    start = [RAY, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2"]
    start += ["--include-dashboard", "false", "--disable-usage-stats"]
    started = subprocess.run(start, env=env, capture_output=True, text=True, timeout=180)
    if started.returncode != 0:
        pytest.skip(f"could not start a local Ray cluster: {started.stderr[-500:]}")
    try:
        yield f"127.0.0.1:{port}"
    finally:
        import ray

        ray.shutdown()
        subprocess.run([RAY, "stop", "--force"], env=env, capture_output=True, timeout=120)


def test_two_ray_workers_fill_one_buffer(ray_cluster, teacher, tmp_path):
    factory = functools.partial(make_env, "LunarLander-v3")
    data = collect_teacher_dataset(
        factory, teacher, 3, tmp_path / "ray", workers=2, ray_address=ray_cluster, progress=False
    )
    rows = TeacherDataset.load(tmp_path / "ray").all_rows
    assert rows["episode"].unique().tolist() == [0, 1, 2] and len(rows) == len(data)
    for e in range(3):
        mine = rows[rows["episode"] == e]
        assert torch.equal(mine["step"], torch.arange(len(mine)))
        assert mine["next", "reward"].sum().item() == pytest.approx(data.meta["teacher_returns"][e], rel=1e-4)
    assert len(set(data.meta["teacher_returns"])) == 3  # the two workers play different episodes
