"""The ``protopool`` commands' flags: one function per command adds them, with argparse
types that stop a bad value at the parser (exit 2) and defaults read from the config
dataclasses (never typed twice)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from torchrl.envs import ExplorationType

from torchrl_protopool.data.collect import BATCHED_ENVS, FRAMED_ENVS
from torchrl_protopool.objectives import DEFAULT_CLUSTER_COEFFS
from torchrl_protopool.runs import RUN_FILE
from torchrl_protopool.teachers import DEMO_TEACHER_ENV
from torchrl_protopool.training import ClosedLoopGate, DistillConfig, OnlineConfig, SizeSearchConfig
from torchrl_protopool.training.editing import DEFAULT_REFIT, DEFAULT_REFIT_EPOCHS, PROTOTYPE_REFIT_EPOCHS, REFITS
from torchrl_protopool.training.online import KEEP

__all__ = [
    "COUNT",
    "EXPLORATION_TYPES",
    "FRACTION",
    "NON_NEGATIVE_FLOAT",
    "POSITIVE_FLOAT",
    "POSITIVE_INT",
    "UNIT_INTERVAL",
    "collect_flags",
    "demo_flags",
    "distill_flags",
    "edit_flags",
    "evaluate_flags",
    "explain_flags",
    "online_flags",
    "out_seed",
    "size_flags",
    "teacher_flags",
    "train_teacher_flags",
    "verify_flags",
]

TEACHER_HELP = (
    "'demo' (the bundled LunarLander teacher), 'carracing-ppo' (the project's CarRacing PPO), a "
    "third-party teacher (lunarlander-ac, lunarlander-td3, pong-dqn; see --weights), the teacher.pt "
    "written by train-teacher, train-teacher's --out folder, sb3:ENV_ID:PATH (a Stable-Baselines3 .zip; "
    "--weights: its VecNormalize statistics), or cleanrl:ENV_ID:PATH (a CleanRL agent's .cleanrl_model state dict)"
)
WEIGHTS_HELP = (
    "a third-party teacher's state dict (default: under $PROTOPOOL_TEACHERS_DIR), or a teacher.pt for carracing-ppo "
    "(default: the shipped one)"
)
#: the errors a user can fix from the command line: printed as one line (``--debug``: traceback)
EXPLORATION_TYPES = {"deterministic": ExplorationType.DETERMINISTIC, "random": ExplorationType.RANDOM}


def _bounded(
    kind: type, low: float, *, strict: bool, high: float | None = None, closed: bool = False
) -> Callable[[str], float]:
    """An argparse type: ``kind(value)`` within [low, high) (``strict``: above ``low``;
    ``closed``: up to ``high`` included), so a bad value stops at the parser (exit 2) with a
    message, not deep in the library."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        above = value > high if closed else value >= high if high is not None else False
        if (value <= low if strict else value < low) or above:
            bound = f"> {low}" if strict else f">= {low}"
            top = f" and {'<=' if closed else '<'} {high}" if high is not None else ""
            raise argparse.ArgumentTypeError(f"must be {bound}{top}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


POSITIVE_INT = _bounded(int, 0, strict=True)
COUNT = _bounded(int, 0, strict=False)
POSITIVE_FLOAT = _bounded(float, 0.0, strict=True)
FRACTION = _bounded(float, 0.0, strict=False, high=1.0)
UNIT_INTERVAL = _bounded(float, 0.0, strict=False, high=1.0, closed=True)
NON_NEGATIVE_FLOAT = _bounded(float, 0.0, strict=False)


def out_seed(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--out", default=out, help=f"output folder, where its {RUN_FILE} is written (default: {out})")
    p.add_argument("--seed", type=int, default=0)


def teacher_flags(p: argparse.ArgumentParser, default: str | None, default_help: str) -> None:
    p.add_argument("--teacher", default=default, help=f"{TEACHER_HELP} (default: {default_help})")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    p.add_argument(
        "--out-of-bounds",
        choices=("clip", "error"),
        default="clip",
        help="a continuous teacher whose actions leave the env's box (an unbounded Gaussian mean): 'clip' distils "
        "the clipped action the env executes (default, with a warning saying how often), 'error' refuses it",
    )


def train_teacher_flags(p: argparse.ArgumentParser) -> None:
    out_seed(p, "runs/teacher")
    p.add_argument("--env", default=DEMO_TEACHER_ENV)
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="agent steps (the collector's frames, after action repeat); default 1,500,000 "
        "(CarRacing-v3: 375,000, i.e. 3M game frames at action repeat 8; HalfCheetah-v5: 1,000,000)",
    )
    p.add_argument(
        "--num-envs", type=POSITIVE_INT, default=None, help="default: 8 (CarRacing-v3: 4, in worker processes)"
    )
    p.add_argument(
        "--frames-per-batch",
        type=POSITIVE_INT,
        default=None,
        help="agent steps per PPO batch (default: 8192; CarRacing-v3: 2048; HalfCheetah-v5: 4096)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=POSITIVE_INT,
        default=None,
        help="batches between checkpoints, where a rerun resumes (default: 5; CarRacing-v3: 2)",
    )
    p.add_argument("--eval-episodes", type=COUNT, default=20)


def collect_flags(p: argparse.ArgumentParser) -> None:
    out_seed(p, "runs/collect")
    teacher_flags(p, "demo", "demo")
    p.add_argument("--episodes", type=POSITIVE_INT, default=30)
    p.add_argument(
        "--exploration",
        choices=tuple(EXPLORATION_TYPES),
        default="deterministic",
        help="how the teacher acts: its mode / greedy action, or a draw from its distribution "
        "(the stored label is always its deterministic answer)",
    )
    p.add_argument(
        "--epsilon", type=UNIT_INTERVAL, default=None, help="epsilon-greedy on top (discrete teachers), in [0, 1]"
    )
    p.add_argument("--frame-size", default=None, help="store a small frame per state, e.g. 60x90")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
    p.add_argument("--workers", type=POSITIVE_INT, default=1, help="env worker processes (MultiSyncCollector)")
    p.add_argument(
        "--num-envs",
        type=POSITIVE_INT,
        default=None,
        help=f"envs stepping together in this process (default: {BATCHED_ENVS}, {FRAMED_ENVS} with frames, "
        "1 with workers)",
    )
    p.add_argument("--ray-address", default=None, help="run the workers on this Ray cluster (RayCollector)")


def size_flags(p: argparse.ArgumentParser) -> None:
    """The pool's size: fixed, or searched (``--size auto``)."""
    p.add_argument(
        "--prototypes",
        type=POSITIVE_INT,
        default=None,
        help="P, a fixed pool size (default: max(8, 2 × the number of actions))",
    )
    p.add_argument("--slots", type=POSITIVE_INT, default=None, help="S, slots per action (default: 2)")
    p.add_argument(
        "--size",
        choices=("auto",),
        default=None,
        help="auto: train the smallest pool (P doubling from the number of actions, S 2 or 3) within tolerance "
        "of an MLP head on held-out episodes (curve in size_search.json / .png); default: --prototypes/--slots",
    )
    sizing = SizeSearchConfig()
    p.add_argument(
        "--max-prototypes",
        type=POSITIVE_INT,
        default=sizing.max_prototypes,
        help="with --size auto: the largest P tried (default: max(64, 8 × the number of actions))",
    )
    p.add_argument(
        "--search-epochs",
        type=POSITIVE_INT,
        default=sizing.epochs,
        help="with --size auto: each candidate's (compressed) epochs",
    )


def distill_flags(p: argparse.ArgumentParser) -> None:
    out_seed(p, "runs/distill")
    teacher_flags(p, None, "the teacher in the run.json of --data or of its parent, else demo")
    p.add_argument("--data", default="runs/collect", help="a run folder of collect, or its data folder")
    p.add_argument("--eval-episodes", type=COUNT, default=30)
    p.add_argument(
        "--max-eval-episodes",
        type=COUNT,
        default=ClosedLoopGate.max_episodes,
        help="while the evaluation cannot tell whether the student is within a tenth of the teacher's return, it "
        "plays more episodes, doubling, up to this many",
    )
    size_flags(p)
    cfg = DistillConfig()
    p.add_argument("--init", choices=("kmeans", "random"), default=cfg.init)
    p.add_argument("--distill", choices=("ce", "kl", "mse"), default=cfg.distill, help="default: ce / mse")
    p.add_argument("--epochs", type=POSITIVE_INT, default=cfg.epochs)
    p.add_argument("--batch-size", type=POSITIVE_INT, default=cfg.batch_size)
    p.add_argument("--lr", type=POSITIVE_FLOAT, default=cfg.lr)
    p.add_argument("--freeze-last", type=COUNT, default=cfg.freeze_last)
    p.add_argument(
        "--val-fraction", type=FRACTION, default=cfg.val_fraction, help="episodes held out to choose the kept epoch"
    )
    cluster, separation = DEFAULT_CLUSTER_COEFFS["discrete"]  # the same for continuous students
    p.add_argument("--cluster-coeff", type=NON_NEGATIVE_FLOAT, default=None, help=f"default: {cluster}")
    p.add_argument("--separation-coeff", type=NON_NEGATIVE_FLOAT, default=None, help=f"default: {separation}")
    p.add_argument("--push-start", type=COUNT, default=cfg.push.start, help="first push epoch")
    p.add_argument("--push-every", type=POSITIVE_INT, default=cfg.push.every, help="epochs between pushes")
    p.add_argument(
        "--collapse-guard",
        action=argparse.BooleanOptionalAction,
        default=cfg.collapse_guard,
        help="at each push, re-seed prototypes no slot uses while slots share others (DistillConfig.collapse_guard)",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="compile the training step with torch.compile (faster steps after seconds of compiling; "
        "on a CPU it needs a C++ compiler)",
    )
    p.add_argument("--logger", choices=("csv", "tensorboard"), default="csv")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in --out")
    online_flags(p)


def online_flags(p: argparse.ArgumentParser) -> None:
    online = OnlineConfig()
    p.add_argument("--online", type=COUNT, default=0, help="DAgger rounds after the offline epochs (0: none)")
    p.add_argument(
        "--online-frames", type=POSITIVE_INT, default=online.frames_per_round, help="states collected per round"
    )
    p.add_argument(
        "--online-eval-episodes",
        type=COUNT,
        default=online.eval_episodes,
        help="student episodes after each round (0: none, no plot)",
    )
    p.add_argument(
        "--beta",
        type=UNIT_INTERVAL,
        default=online.beta,
        help=f"round 0's chance of the teacher's action, in [0, 1] (×{online.beta_decay} per round)",
    )
    p.add_argument(
        "--keep",
        choices=KEEP,
        default=online.keep,
        help="the student left after the rounds: of the rounds' and a fresh one trained on the aggregated dataset, "
        "the most faithful on held-out visited episodes; the fresh one; the round agreeing most on its evaluation "
        "episodes; or the last round's",
    )


def evaluate_flags(p: argparse.ArgumentParser) -> None:
    out_seed(p, "runs/evaluate")
    p.add_argument(
        "--run",
        default=None,
        help=f"the run folder of distill whose {RUN_FILE} names the teacher, student and data not given as flags "
        "(default: the folder of --student when it has one, else runs/distill)",
    )
    teacher_flags(p, None, "the run's")
    p.add_argument("--student", default=None, help="a student.pt (default: the run's)")
    p.add_argument("--data", default=None, help="teacher dataset for fidelity on its states (default: the run's)")
    p.add_argument("--eval-episodes", type=COUNT, default=30)


def explain_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help=f"a run folder of distill or demo, e.g. runs/distill (reads its {RUN_FILE})")
    teacher_flags(p, None, f"{RUN_FILE}'s")
    p.add_argument("--student", default=None, help=f"default: {RUN_FILE}'s")
    p.add_argument("--data", default=None, help=f"default: {RUN_FILE}'s")
    p.add_argument("--out", default=None, help="default: RUN_DIR/report")
    p.add_argument("--steps", type=POSITIVE_INT, default=400, help="steps of the explained evaluation episode")
    p.add_argument(
        "--ablation-episodes",
        type=COUNT,
        default=0,
        help="paired episodes per prototype of the report's in-env ablation (M + 1 evaluations; 0: left out)",
    )


def demo_flags(p: argparse.ArgumentParser) -> None:
    out_seed(p, "runs/demo")
    p.add_argument(
        "--epochs", type=POSITIVE_INT, default=None, help=f"distillation epochs (default {DistillConfig().epochs})"
    )


def verify_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", help="a teacher dataset folder, or the run folder of collect")


def _edit_value(kind: str) -> Callable[[str], tuple]:
    """An argparse type for one edit: ``P`` / ``P,P`` (``drop``), ``P=ROW`` (``pin``),
    ``P=PATH`` (``pin-nearest``), ``A:S=P`` (``fix``); a malformed value stops at the parser."""
    forms = {"drop": "P or P,P,...", "pin": "P=ROW", "pin-nearest": "P=OBS.npy", "fix": "ACTION:SLOT=P"}

    def parse(text: str) -> tuple:
        try:
            if kind == "drop":
                return tuple(int(p) for p in text.split(","))
            left, right = text.split("=", 1)
            if kind == "fix":
                action, slot = left.split(":")
                return (int(action), int(slot)), int(right)
            return int(left), right if kind == "pin-nearest" else int(right)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--{kind} takes {forms[kind]} (integers), got {text!r}") from None

    parse.__name__ = kind
    return parse


def edit_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "run", help=f"the run folder of distill or demo whose student is edited (reads its {RUN_FILE}; never written)"
    )
    p.add_argument(
        "--out", default="runs/edit", help=f"the new run folder: {RUN_FILE}, student.pt, edit.json (default: runs/edit)"
    )
    p.add_argument("--force", action="store_true", help="write into --out even if it is a folder that is not empty")
    teacher_flags(p, None, f"{RUN_FILE}'s")
    p.add_argument("--student", default=None, help=f"default: {RUN_FILE}'s")
    p.add_argument("--data", default=None, help=f"the dataset the student was distilled from (default: {RUN_FILE}'s)")
    p.add_argument(
        "--drop",
        type=_edit_value("drop"),
        action="append",
        default=[],
        metavar="P[,P...]",
        help="drop prototypes: they pass nothing to any slot, and slots re-pick among the rest",
    )
    p.add_argument(
        "--pin",
        type=_edit_value("pin"),
        action="append",
        default=[],
        metavar="P=ROW",
        help="hold prototype P at the latent of dataset row ROW",
    )
    p.add_argument(
        "--pin-nearest",
        type=_edit_value("pin-nearest"),
        action="append",
        default=[],
        metavar="P=OBS.npy",
        help="hold prototype P at the dataset state whose observation is nearest the one saved in OBS.npy (numpy.save)",
    )
    p.add_argument(
        "--fix",
        type=_edit_value("fix"),
        action="append",
        default=[],
        metavar="A:S=P",
        help="slot S of action A holds prototype P",
    )
    p.add_argument(
        "--refit",
        choices=REFITS,
        default=DEFAULT_REFIT,
        help="what trains after the edits: W, W and the slot assignment, W and the prototypes left free "
        "(then pushed onto real states), or nothing",
    )
    p.add_argument(
        "--epochs",
        type=POSITIVE_INT,
        default=None,
        help=f"the refit's epochs (default {DEFAULT_REFIT_EPOCHS}; {PROTOTYPE_REFIT_EPOCHS} with --refit "
        "weights+prototypes, the first half moving the prototypes)",
    )
    cfg = DistillConfig()
    p.add_argument("--lr", type=POSITIVE_FLOAT, default=cfg.lr)
    p.add_argument("--batch-size", type=POSITIVE_INT, default=cfg.batch_size)
    p.add_argument(
        "--val-fraction",
        type=FRACTION,
        default=cfg.val_fraction,
        help="episodes held out (with --seed, the run's own held-out episodes when both are distill's)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=cfg.seed,
        help="the refit's seed and held-out split (the seed the run was distilled with), and the "
        "evaluation's (as distill's)",
    )
    p.add_argument(
        "--eval-episodes",
        type=COUNT,
        default=10,
        help="episodes of the student before and after, the same ones (0: fidelity only)",
    )
