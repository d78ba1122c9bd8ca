"""``torch.compile`` for the distillation step: when it can run, and how it is called."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import torch

__all__ = ["check_compile", "compiled_step", "cpp_compiler", "inductor_cache_dir"]


def cpp_compiler() -> str | None:
    """The C++ compiler ``torch.compile`` would build CPU kernels with (``$CXX``, ``g++``,
    ``clang++`` or ``c++`` on the PATH), or ``None``."""
    names = [os.environ.get("CXX"), "g++", "clang++", "c++"]
    return next((path for name in names if name and (path := shutil.which(name))), None)


def inductor_cache_dir() -> Path:
    """Where TorchInductor keeps the kernels it compiled: ``$TORCHINDUCTOR_CACHE_DIR`` when set,
    else ``$XDG_CACHE_HOME/torchrl_protopool/inductor`` (``~/.cache/...`` without it).

    Inductor's own default sits in the temporary folder (``/tmp/torchinductor_<user>``), which
    many machines empty at boot, and a cold cache costs a compiled run more than it saves.
    """
    if set_dir := os.environ.get("TORCHINDUCTOR_CACHE_DIR"):
        return Path(set_dir)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchrl_protopool" / "inductor"


def compiled_step(fn: Callable) -> Callable:
    """``fn`` through ``torch.compile`` as ``Distiller(compile=True)`` runs its step: static
    shapes, and random numbers from torch's own generator (``fallback_random``), so the Gumbel
    noise is the eager run's. Its kernels are cached in :func:`inductor_cache_dir`, so a later
    run on the machine skips their compilation."""
    # Inductor reads the variable when it first caches, so set before the first compiled call
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(inductor_cache_dir()))
    return torch.compile(fn, dynamic=False, options={"fallback_random": True})


def check_compile(device: torch.device, members: int) -> None:
    """Refuse ``compile=True`` where it cannot run: the CPU without a C++ compiler, or
    several vmapped members (the compiled step is the one-student one)."""
    if device.type == "cpu" and cpp_compiler() is None:
        raise ValueError(
            "compile=True on the CPU needs a C++ compiler for torch.compile (g++, clang++ or $CXX on the PATH): "
            "install one (e.g. apt install g++), or drop compile."
        )
    if members > 1:
        raise ValueError(
            f"compile=True compiles the one-student step; these {members} seeds train vmapped: "
            "drop compile, or train them one Distiller per seed."
        )
