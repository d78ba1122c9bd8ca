"""``protopool``: train a teacher, collect its dataset, distil, evaluate, explain, or run the demo.

Every command writes a ``run.json`` in its ``--out`` that the next one reads, so the chain
``protopool collect``, ``protopool distill``, ``protopool evaluate``, ``protopool explain runs/distill``
needs no path flags."""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import torch

from torchrl_protopool.cli import commands, flags
from torchrl_protopool.cli.flags import POSITIVE_INT
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.errors import ProtopoolError
from torchrl_protopool.locking import run_lock
from torchrl_protopool.runs import write_metrics

__all__ = ["COMMANDS", "INTERRUPTED", "USER_ERRORS", "build_parser", "main"]

USER_ERRORS = (
    ProtopoolError,  # the package's own: each message names the fix
    OSError,  # a missing file, a folder that is a file, no permission, a full disk
    ValueError,
)
#: the exit status of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)
INTERRUPTED = 130


class Command(NamedTuple):
    name: str
    run: Callable[[argparse.Namespace], dict | None]
    help: str
    flags: Callable[[argparse.ArgumentParser], None]


COMMANDS = (
    Command(
        "train-teacher",
        commands.train_teacher_command,
        "train a PPO teacher with TorchRL (resumes from --out)",
        flags.train_teacher_flags,
    ),
    Command(
        "collect",
        commands.collect_command,
        "collect a teacher dataset into a replay buffer on disk",
        flags.collect_flags,
    ),
    Command(
        "distill",
        commands.distill_command,
        "distil a teacher dataset into Shared-PW-Net (resumes from --out)",
        flags.distill_flags,
    ),
    Command(
        "evaluate", commands.evaluate_command, "evaluate a distilled student against its teacher", flags.evaluate_flags
    ),
    Command(
        "explain", commands.explain_command, "write the HTML explanation report of a run folder", flags.explain_flags
    ),
    Command(
        "edit",
        commands.edit_command,
        "edit a run's student (drop, pin, fix prototypes), refit it, compare: a new run folder",
        flags.edit_flags,
    ),
    Command(
        "demo", commands.demo_command, "bundled teacher → 30 episodes → Shared-PW-Net → evaluation", flags.demo_flags
    ),
    Command(
        "verify",
        commands.verify_command,
        "check a teacher dataset: its files, sizes, hashes, meta.json and values",
        flags.verify_flags,
    ),
)


def build_parser() -> argparse.ArgumentParser:
    """The ``protopool`` argument parser: one sub-command per entry of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="protopool", description=__doc__)
    parser.add_argument(
        "--threads", type=POSITIVE_INT, default=1, help="torch CPU threads (tiny nets run fastest on 1)"
    )
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error, not one line")
    parser.add_argument(
        "--device",
        default=None,
        help="where teachers and students act and train, e.g. cpu, cuda, cuda:1 (default: cuda when available); "
        "envs step on the CPU",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        p.set_defaults(fn=command.run)
        command.flags(p)
    return parser


def _written_folder(args: argparse.Namespace) -> str | None:
    """The folder a command writes, locked for its duration (under torchrun only rank 0
    writes: the other ranks take no lock)."""
    # edit locks its --out itself, once it is sure that --out is not the run it reads
    if os.environ.get("RANK", "0") != "0" or args.command in ("explain", "verify", "edit"):
        return None
    return getattr(args, "out", None)


def _resume_hint(args: argparse.Namespace) -> str:
    """How to go on after Ctrl-C: the commands that checkpoint resume when run again."""
    if args.command in ("train-teacher", "distill", "demo"):
        return f"run the same command again to resume from the last checkpoint in {args.out}."
    return "nothing was kept; run the command again."


@contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Show the package's own warnings as one ``warning: …`` line: their messages say what to
    do, and the file and source line they were raised from mean nothing to a user of the
    command line. Other packages' warnings keep Python's format."""
    default = warnings.formatwarning

    def formatted(message, category, filename, lineno, line=None) -> str:
        if category.__module__.startswith("torchrl_protopool"):
            return f"warning: {' '.join(str(message).split())}\n"
        return default(message, category, filename, lineno, line)

    warnings.formatwarning = formatted
    try:
        yield
    finally:
        warnings.formatwarning = default


def main(argv: list[str] | None = None) -> int:
    """Run ``protopool`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        args.device = resolve_device(args.device)
        with _one_line_warnings(), run_lock(_written_folder(args)):
            metrics = args.fn(args)
    except USER_ERRORS as err:
        if args.debug:
            raise
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)  # one line, whatever the message
        return 1
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"interrupted: {_resume_hint(args)}", file=sys.stderr)
        return INTERRUPTED
    if metrics is not None:  # demo and explain write their own; other torchrun ranks write nothing
        write_metrics(Path(args.out), metrics)
        print(f"metrics: {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
