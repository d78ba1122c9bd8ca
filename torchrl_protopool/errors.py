"""The one base of the errors a user can fix.

Every error the library raises for a cause on the user's side (a wrong file, a folder another
run holds, a teacher that does not fit the env, a diverged run) is a :class:`ProtopoolError`
whose message says what to do; the command line prints such an error as one line instead of a
traceback. Each keeps its builtin base too (``SpecMismatchError`` is a ``ValueError``,
``RunError`` a ``FileNotFoundError``, ...), so ``except ValueError`` still catches it.

Examples:
    >>> from torchrl_protopool import CheckpointError, ProtopoolError
    >>> issubclass(CheckpointError, ProtopoolError) and issubclass(CheckpointError, RuntimeError)
    True
"""

from __future__ import annotations

__all__ = ["ProtopoolError"]


class ProtopoolError(Exception):
    """An error the user can fix: its message names the fix (the CLI prints it as one line)."""
