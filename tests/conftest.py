from __future__ import annotations

import os

# tests/test_ray.py runs a loopback-only Ray cluster. Ray reads these when it is imported
# (torchrl may import it), so they are set before anything else: no token authentication
# (Ray ≥ 2.52 requires one otherwise), and every node address on the loopback interface
# (Ray's local-only mode; otherwise it rewrites 127.0.0.1 to the machine's IP)
os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import sys
from pathlib import Path

# the third-party teachers' weights lie beside the checkout in this project's layout; a user
# points PROTOPOOL_TEACHERS_DIR at their own copy (tests that need them skip when absent)
SHARED_TEACHERS = Path(__file__).resolve().parents[2] / "shared" / "teachers"
if SHARED_TEACHERS.is_dir():
    os.environ.setdefault("PROTOPOOL_TEACHERS_DIR", str(SHARED_TEACHERS))
# the paper harness lives beside the benchmark scripts, not in the package
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

# the environment above must be set before these imports
import pytest  # noqa: E402
import torch  # noqa: E402

from torchrl_protopool import collect_teacher_dataset, make_env, wrap_teacher  # noqa: E402
from torchrl_protopool.teachers import build_ppo_actor, load_demo_teacher  # noqa: E402

torch.set_num_threads(1)  # the nets are tiny: one thread is fastest and leaves a core free

#: the devices a device-aware test runs on: the CPU always, CUDA where there is one
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(scope="session")
def teacher():
    env = make_env("LunarLander-v3")
    return wrap_teacher(load_demo_teacher(env), env=env)


@pytest.fixture(scope="session")
def continuous_teacher():
    """An untrained (seeded) continuous PPO actor: enough for shapes and plumbing."""
    torch.manual_seed(0)
    env = make_env("LunarLanderContinuous-v3")
    return wrap_teacher(build_ppo_actor(env), env=env)


@pytest.fixture(scope="session")
def dataset(teacher, tmp_path_factory):
    """Three real episodes of the bundled teacher, on disk."""
    path = tmp_path_factory.mktemp("data") / "ll"
    return collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 3, path, seed=1, progress=False)


@pytest.fixture(scope="session")
def continuous_dataset(continuous_teacher, tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "llc"
    env = make_env("LunarLanderContinuous-v3")
    return collect_teacher_dataset(env, continuous_teacher, 4, path, seed=1, progress=False)
