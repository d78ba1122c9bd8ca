"""The doctests' namespace: ``pytest --doctest-modules torchrl_protopool`` runs every
``Examples:`` block of the package's docstrings with these names already defined, so the
examples stay short:

- every top-level name of ``torchrl_protopool`` (``make_env``, ``SharedPWNet``, ...),
  ``torch`` and ``load_demo_teacher``;
- ``env``: ``make_env("LunarLander-v3")``; ``teacher``: the bundled demo teacher wrapped;
- ``dataset``: 2 episodes of that teacher, collected into a temporary folder;
- ``student``: an untrained ``SharedPWNet(teacher, 8, 2)`` (a fresh one for each docstring).

Each docstring runs in a temporary working directory, so an example may write ``runs/...``.
Nothing here is imported before a doctest needs it: ``tests/conftest.py`` sets up the
environment before torch and torchrl are imported.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def _doctest_objects(tmp_path_factory) -> dict:
    import torch

    import torchrl_protopool
    from torchrl_protopool.teachers import load_demo_teacher

    torch.set_num_threads(1)  # the nets are tiny: one thread is fastest and leaves a core free
    env = torchrl_protopool.make_env("LunarLander-v3")
    teacher = torchrl_protopool.wrap_teacher(load_demo_teacher(env), env=env)
    path = tmp_path_factory.mktemp("doctest-data") / "dataset"
    dataset = torchrl_protopool.collect_teacher_dataset(env, teacher, 2, path, seed=0, progress=False)
    names = {name: getattr(torchrl_protopool, name) for name in torchrl_protopool.__all__}
    return {**names, "torch": torch, "load_demo_teacher": load_demo_teacher, "env": env, "teacher": teacher,
            "dataset": dataset}  # fmt: skip


@pytest.fixture(autouse=True)
def _doctest_context(request):
    """For a doctest only: the shared objects, a fresh student and a temporary directory."""
    if type(request.node).__name__ != "DoctestItem":
        yield
        return
    import torch

    from torchrl_protopool import SharedPWNet

    objects = request.getfixturevalue("_doctest_objects")
    namespace = request.getfixturevalue("doctest_namespace")
    torch.manual_seed(0)
    namespace.update(objects, student=SharedPWNet(objects["teacher"], 8, 2))
    request.getfixturevalue("monkeypatch").chdir(request.getfixturevalue("tmp_path"))
    yield
