"""Every public error of the package is a ``ProtopoolError`` (the CLI prints those as one line),
and keeps the builtin base callers already catch."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import torchrl_protopool
from torchrl_protopool import ProtopoolError


def public_errors() -> dict[str, type[Exception]]:
    """The exception classes (warnings aside) named in the ``__all__`` of the package and of
    each of its modules, by where they are defined."""
    modules = [torchrl_protopool]
    for info in pkgutil.walk_packages(torchrl_protopool.__path__, "torchrl_protopool."):
        modules.append(importlib.import_module(info.name))
    found: dict[str, type[Exception]] = {}
    for module in modules:
        for name in getattr(module, "__all__", ()):
            obj = getattr(module, name)
            if isinstance(obj, type) and issubclass(obj, Exception) and not issubclass(obj, Warning):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


ERRORS = public_errors()
#: the builtin base each error had before ``ProtopoolError``: ``except ValueError`` etc. still work
BUILTIN_BASES = {
    "SpecMismatchError": ValueError,
    "TeacherSplitError": ValueError,
    "RunLockedError": RuntimeError,
    "NonFiniteLossError": RuntimeError,
    "RunError": FileNotFoundError,
    "CheckpointError": RuntimeError,
    "DatasetError": RuntimeError,
}


def test_the_walk_finds_the_known_errors():
    names = {cls.__name__ for cls in ERRORS.values()}
    assert set(BUILTIN_BASES) | {"ProtopoolError"} <= names, sorted(names)


@pytest.mark.parametrize("where", sorted(ERRORS))
def test_each_public_error_is_a_protopool_error(where):
    cls = ERRORS[where]
    assert issubclass(cls, ProtopoolError), (
        f"{where} is a public error but not a ProtopoolError: derive it from "
        "torchrl_protopool.errors.ProtopoolError (beside its builtin base), with a message that names the fix"
    )


@pytest.mark.parametrize("name", sorted(BUILTIN_BASES))
def test_each_error_keeps_its_builtin_base(name):
    (cls,) = [c for c in ERRORS.values() if c.__name__ == name]
    assert issubclass(cls, BUILTIN_BASES[name])
    with pytest.raises(BUILTIN_BASES[name]):
        raise cls("the message names the fix")


def test_warnings_are_not_errors():
    from torchrl_protopool.training.gate import LowFidelityWarning

    assert not issubclass(LowFidelityWarning, ProtopoolError)
    assert all(not issubclass(cls, Warning) for cls in ERRORS.values())
