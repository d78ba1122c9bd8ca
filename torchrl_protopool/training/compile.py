"""``torch.compile`` for the distillation step: when it can run, and how it is called."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable

import torch

__all__ = ["check_compile", "compiled_step", "cpp_compiler"]


def cpp_compiler() -> str | None:
    """The C++ compiler ``torch.compile`` would build CPU kernels with (``$CXX``, ``g++``,
    ``clang++`` or ``c++`` on the PATH), or ``None``."""
    names = [os.environ.get("CXX"), "g++", "clang++", "c++"]
    return next((path for name in names if name and (path := shutil.which(name))), None)


def compiled_step(fn: Callable) -> Callable:
    """``fn`` through ``torch.compile`` as ``Distiller(compile=True)`` runs its step: static
    shapes, and random numbers from torch's own generator (``fallback_random``), so the Gumbel
    noise is the eager run's."""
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
