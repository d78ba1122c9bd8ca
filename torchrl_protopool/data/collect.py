"""Collect a teacher dataset: run the teacher with a TorchRL collector and store its states.

:func:`collect_teacher_dataset` and its pipeline, one function each: check the request
(:func:`_acting_mode`, :func:`_checked_env`), build the acting policy and the collector
(:mod:`~torchrl_protopool.data.collectors`, over one env or ``num_envs`` stepping together:
:mod:`~torchrl_protopool.data.vector_envs`, storing small frames:
:mod:`~torchrl_protopool.data.frames`), cut its output into whole episodes, number and label
them (:func:`_gather`), store them in a growing scratch buffer and compact it into the saved
dataset (:mod:`~torchrl_protopool.data.scratch_rows`, :func:`_saved`), with its ``meta.json``
(:func:`_meta`).
"""

from __future__ import annotations

import functools
import shutil
import warnings
from collections.abc import Callable, Iterator
from itertools import islice
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector
from torchrl.envs import EnvBase, ExplorationType
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.data.collectors import acting_policy, local_collector, whole_episodes, worker_collector
from torchrl_protopool.data.episodes import counted_env
from torchrl_protopool.data.format import FORMAT, DatasetError
from torchrl_protopool.data.frames import PIXELS, framed_factory
from torchrl_protopool.data.scratch_rows import ScratchRows, compact
from torchrl_protopool.data.teacher_dataset import TeacherDataset
from torchrl_protopool.data.vector_envs import DirectCollector, EpisodeBudget
from torchrl_protopool.envs import keep_num_threads, with_counters
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import isolated_rng

__all__ = ["collect_teacher_dataset"]

#: the two ways a teacher acts, as ``meta.json`` names them
_MODES = {ExplorationType.DETERMINISTIC: "deterministic", ExplorationType.RANDOM: "random"}
#: envs to step together by default (``protopool collect``, the demo) without frames, and with
#: them (rendering makes each step dearer, so fewer envs pay off); ``benchmarks/collect_speed.py``
#: measures the choice
BATCHED_ENVS, FRAMED_ENVS = 128, 8
#: rows of ended episodes labelled and stored in one call: a call per episode would pay the
#: teacher's and the storage's per-call cost for each of many short episodes
_LABEL_ROWS = 2048


def collect_teacher_dataset(
    env: EnvBase | Callable[[], EnvBase],
    teacher: Teacher,
    episodes: int = 30,
    path: str | Path | None = None,
    *,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    epsilon: float = 0.0,
    frame_size: tuple[int, int] | None = None,
    max_frames: int = 1_000_000,
    frames_per_batch: int = 250,
    seed: int = 0,
    num_envs: int = 1,
    workers: int = 1,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    device: torch.device | str | None = None,
) -> TeacherDataset:
    """Run the teacher with a TorchRL collector and store the states of its complete episodes.

    The kept episodes are numbered by the ``episode`` column in the order they end (``step``
    counts from 0 within each); every state's label is the teacher's deterministic answer,
    whatever it executed. With one env, TorchRL's :class:`~torchrl.collectors.Collector`
    hands each whole trajectory over as it ends. With ``num_envs`` > 1 the envs step together
    in this process: in gymnasium's ``SyncVectorEnv`` (under TorchRL's
    :class:`~torchrl.envs.GymWrapper`) when gymnasium can rebuild the factory's env from its
    spec, and then they begin exactly ``episodes`` episodes and all are kept; else in TorchRL's
    :class:`~torchrl.envs.SerialEnv`, which keeps the first ``episodes`` to end, as do the
    ``workers``. A teacher acting deterministically without ``epsilon`` on such a vector env
    of an env carrying only the counters (and the frames it stores) steps it directly
    (:class:`~torchrl_protopool.data.vector_envs.DirectCollector`: the Collector's dataset,
    faster). The same arguments and seed give the same dataset; each ``num_envs`` or
    ``workers`` keeps other episodes. Nothing drawn from torch's global generator is left
    changed: the collection runs on it seeded with ``seed`` and restores it afterwards.

    Args:
        env: a single (unbatched) env of the teacher, e.g. ``make_env("LunarLander-v3")``,
            or a picklable factory of one (needed with ``num_envs`` or ``workers`` > 1); with ``frame_size``
            it must render ``"pixels"`` (``from_pixels=True``).
        teacher: the wrapped teacher.
        episodes: complete episodes to keep (the paper: 30).
        path: dataset folder; the dataset is saved there when given.
        exploration_type: how the teacher picks its action: ``ExplorationType.DETERMINISTIC``
            (its mode / greedy action) or ``ExplorationType.RANDOM`` (a draw from its
            distribution). The stored label is always the teacher's deterministic answer.
        epsilon: with a discrete teacher, the probability of executing a uniformly random
            action instead (TorchRL's ``EGreedyModule``; the paper's Pong protocol: 0.0495).
        frame_size: (height, width) of a small frame stored per state for visualisation,
            shrunk from each rendered frame as the env returns it.
        max_frames: safety bound on collected states (the scratch buffer grows with the
            rows actually kept, it is not allocated at this size).
        frames_per_batch: collector batch size (per worker; with ``num_envs`` > 1, split
            over the envs: ``ceil(frames_per_batch / num_envs)`` steps each, at least
            32). It does not change which episodes are kept.
        seed: env and exploration seed.
        num_envs: envs stepping together in this process, the teacher acting on all of
            them in one batched call per step (at most ``episodes`` are made); > 1 needs an
            env factory.
        workers: env worker processes (TorchRL's ``MultiSyncCollector``, one env each).
        ray_address: run the ``workers`` on a Ray cluster instead (TorchRL's
            ``RayCollector``, one remote collector per worker, 1 CPU each), e.g.
            ``"127.0.0.1:6379"`` or ``"auto"``; same dataset format.
        overwrite: replace a dataset already at ``path`` (otherwise a :class:`DatasetError`).
        progress: show a tqdm bar over episodes.
        device: where the teacher acts and labels (default: where its parameters are; a
            teacher elsewhere is refused: move it with ``teacher.to(device)``). The envs step
            and the rows are stored on the CPU.

    Returns:
        The dataset, saved at ``path`` when given.

    Raises:
        ValueError: an invalid request (see the arguments).
        DatasetError: ``path`` holds a dataset and ``overwrite`` is not set, or the disk has no
            room for the rows; then nothing of the new dataset is left, and a dataset already
            at ``path`` is kept.
        RuntimeError: fewer than ``episodes`` episodes ended within ``max_frames`` states.

    Examples:
        >>> env = make_env("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> data = collect_teacher_dataset(env, teacher, episodes=2, path="runs/ll-data")
        >>> data.all_rows["latent"].shape[-1]
        64
        >>> noisy = collect_teacher_dataset(env, teacher, 2, epsilon=0.05, seed=1)  # epsilon-greedy
        >>> noisy.meta["exploration_type"], noisy.meta["epsilon"]
        ('deterministic', 0.05)
        >>> import functools
        >>> factory = functools.partial(make_env, "LunarLander-v3")  # a factory: num_envs > 1 makes its envs
        >>> batched = collect_teacher_dataset(factory, teacher, 8, num_envs=4)  # one teacher call per step
        >>> batched.meta["episodes"], batched.all_rows["episode"].unique().tolist()
        (8, [0, 1, 2, 3, 4, 5, 6, 7])
    """
    exploration_type, epsilon = _acting_mode(exploration_type, epsilon, teacher)
    # a user's env may lack the step counter and return sum read below: added where missing
    env = with_counters(env) if isinstance(env, EnvBase) else functools.partial(counted_env, env)
    probe = _checked_env(env, episodes, num_envs, workers, ray_address, frame_size, path, overwrite)
    device = _teacher_device(teacher, device)
    policy, collector_mode = acting_policy(teacher, exploration_type, epsilon)
    num_envs = min(num_envs, episodes)  # an env more than the episodes asked would only play unkept ones
    made = path is not None and not Path(path).exists()  # a folder this call makes, gone again if it fails
    scratch = Path(path) / ".scratch" if path is not None else None
    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)  # left by an interrupted collection
    rows = ScratchRows(scratch, episodes)
    clipped = _clip_counts(teacher)
    try:
        with isolated_rng(seed):
            common = {
                "total_frames": max_frames,
                "exploration_type": collector_mode,
                **{"policy_device": device, "env_device": "cpu", "storing_device": "cpu"},
            }
            remote = workers > 1 or ray_address is not None
            budget = EpisodeBudget(episodes)  # the in-process vector env's (not the workers')
            collector = (
                worker_collector(framed_factory(env, frame_size), probe, policy, frames_per_batch, seed, workers,
                                 ray_address, common)
                if remote
                else local_collector(env, probe, policy, frames_per_batch, seed, num_envs, frame_size, common, budget)
            )  # fmt: skip
            stream = whole_episodes(
                collector, whole=not remote and num_envs == 1, by_time=num_envs > 1, idle=budget.idle
            )
            returns = _gather(collector, stream, episodes, rows, teacher, frame_size, progress)
        if len(returns) < episodes:
            raise RuntimeError(
                f"only {len(returns)} of {episodes} teacher episodes ended within max_frames={max_frames}: "
                "raise max_frames or check that the env terminates."
            )
        meta = _meta(teacher, len(rows), returns, exploration_type, epsilon, seed)
        meta.update(num_envs=num_envs, workers=workers)  # each count keeps other episodes for a seed
        meta.update(_clip_record(teacher, clipped))
        return _saved(rows, meta, path, scratch)
    except BaseException:
        if made:
            shutil.rmtree(path, ignore_errors=True)  # no half-made dataset folder is left
        raise
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _gather(
    collector: BaseCollector | DirectCollector,
    stream: Iterator[TensorDictBase],
    episodes: int,
    rows: ScratchRows,
    teacher: Teacher,
    frame_size: tuple[int, int] | None,
    progress: bool,
) -> list[float]:
    """Store the first ``episodes`` episodes of ``stream`` in ``rows``, labelled a few thousand
    rows at a time; their returns. Shuts the collector down, however it ends."""
    returns, waiting = [], []  # waiting: ended episodes, labelled and stored together
    try:
        for index, episode in enumerate(tqdm(islice(stream, episodes), total=episodes, disable=not progress)):
            returns.append(float(episode["next", keys.EPISODE_REWARD][-1]))
            waiting.append(_numbered(episode, index))
            if sum(len(e) for e in waiting) >= _LABEL_ROWS:
                _store(rows, waiting, teacher, frame_size)
        _store(rows, waiting, teacher, frame_size)
    finally:
        with keep_num_threads():  # closing a SerialEnv or the workers resets torch's thread count
            collector.shutdown()
    return returns


def _saved(rows: ScratchRows, meta: dict, path: str | Path | None, scratch: Path | None) -> TeacherDataset:
    """The collected rows as a compact dataset, saved at ``path`` when given.

    Replacing a dataset (``overwrite``): the new rows are built aside and ``save()`` swaps them
    in with their meta.json, so a collection killed before the swap leaves the old one whole."""
    replacing = path is not None and (Path(path) / "meta.json").exists()
    if path is not None and not replacing:
        shutil.rmtree(Path(path) / "buffer", ignore_errors=True)  # the rows of a killed collection
    where = scratch / "new" if replacing else (Path(path) if path is not None else None)
    dataset = compact(rows.buffer, meta, where)
    if path is not None:
        dataset.save(path)
        if replacing:  # the rows now live at path, not in the scratch folder the caller removes
            dataset = TeacherDataset.load(path, check_finite=False)
    return dataset


def _teacher_device(teacher: Teacher, device: torch.device | str | None) -> torch.device:
    """``device``, checked to be the teacher's (the teacher's own when ``None``)."""
    if device is None:
        return teacher.device
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    if device != teacher.device:
        raise ValueError(
            f"the teacher is on {teacher.device} but device={str(device)!r} was asked: move it first with "
            f"teacher.to({str(device)!r}), or leave device out to collect where it is."
        )
    return device


def _acting_mode(exploration_type: ExplorationType, epsilon: float, teacher: Teacher) -> tuple[ExplorationType, float]:
    """Check how the teacher acts; ``epsilon`` as a float, as ``meta.json`` records it."""
    if exploration_type not in _MODES:
        raise ValueError(f"exploration_type must be ExplorationType.DETERMINISTIC or RANDOM, got {exploration_type!r}.")
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}.")
    if epsilon > 0 and not teacher.discrete:
        raise ValueError("epsilon-greedy exploration needs a discrete teacher; use exploration_type=RANDOM instead.")
    return exploration_type, float(epsilon)


def _checked_env(
    env: EnvBase | Callable[[], EnvBase],
    episodes: int,
    num_envs: int,
    workers: int,
    ray_address: str | None,
    frame_size: tuple[int, int] | None,
    path: str | Path | None,
    overwrite: bool,
) -> EnvBase:
    """Check the request; returns the env itself, or one made by the factory to look at."""
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}.")
    if num_envs < 1:
        raise ValueError(f"num_envs must be ≥ 1, got {num_envs}.")
    remote = workers > 1 or ray_address is not None
    if num_envs > 1 and remote:
        raise ValueError("num_envs > 1 steps the envs in this process: pass num_envs or workers/ray_address, not both.")
    if (remote or num_envs > 1) and isinstance(env, EnvBase):
        raise ValueError(
            "with num_envs > 1, workers > 1 or ray_address, pass an env factory (picklable for workers), "
            "e.g. functools.partial(make_env, name), not an env."
        )
    if path is not None and (Path(path) / "meta.json").exists() and not overwrite:
        raise DatasetError(f"{path} already holds a teacher dataset: load it, or pass overwrite=True.")
    probe = env if isinstance(env, EnvBase) else env()
    if probe.batch_size != torch.Size([]):
        raise ValueError(f"collect_teacher_dataset needs an unbatched env, got batch_size {tuple(probe.batch_size)}.")
    if frame_size is not None and PIXELS not in probe.observation_spec.keys():
        raise ValueError(f"frame_size needs an env that renders {PIXELS!r}, e.g. make_env(name, from_pixels=True).")
    return probe


def _numbered(episode: TensorDictBase, index: int) -> TensorDictBase:
    """``episode`` with its index and the step of each state in it."""
    episode[keys.EPISODE] = torch.full((len(episode),), index, dtype=torch.long)
    episode[keys.STEP] = episode[keys.STEP_COUNT].reshape(-1)
    return episode


def _store(
    rows: ScratchRows, waiting: list[TensorDictBase], teacher: Teacher, frame_size: tuple[int, int] | None
) -> None:
    """Label and store the ``waiting`` episodes in one call each, and empty the list."""
    if waiting:
        rows.extend(_labelled(torch.cat(waiting), teacher, frame_size), episodes=len(waiting))
        waiting.clear()


def _labelled(rows: TensorDictBase, teacher: Teacher, frame_size: tuple[int, int] | None) -> TensorDictBase:
    """The stored entries of numbered episodes: labelled by the teacher (on its device), framed."""
    teacher.label(rows)
    stored = [*teacher.in_keys, teacher.latent_key, teacher.teacher_action_key, keys.ACTION, keys.EPISODE, keys.STEP]
    stored += [("next", "reward")]
    stored += [teacher.teacher_logits_key] if teacher.logits_key is not None else []
    if frame_size is not None:  # shrunk by the env (frames.ShrinkPixels)
        stored.append(keys.FRAME)
    return rows.select(*stored)


def _meta(
    teacher: Teacher, size: int, returns: list[float], exploration_type: ExplorationType, epsilon: float, seed: int
) -> dict:
    """``meta.json``'s content, with the old ``exploration`` field for older readers."""
    legacy = "deterministic" if exploration_type is ExplorationType.DETERMINISTIC else "sample"
    return {
        "format": FORMAT,
        "size": size,
        "episodes": len(returns),
        "teacher_returns": returns,
        "latent_key": _jsonable(teacher.latent_key),
        "latent_dim": teacher.latent_dim,
        "discrete": teacher.discrete,
        "num_actions": teacher.num_actions,
        "has_logits": teacher.logits_key is not None,
        "label_key": _jsonable(teacher.teacher_action_key),
        "logits_key": _jsonable(teacher.teacher_logits_key),
        "exploration_type": _MODES[exploration_type],
        "epsilon": epsilon,
        "exploration": epsilon if epsilon > 0 else legacy,
        "seed": seed,
    }


def _clip_counts(teacher: Teacher) -> tuple[int, int]:
    clip = teacher.action_clip
    return (clip.clipped, clip.seen) if clip is not None else (0, 0)


def _clip_record(teacher: Teacher, before: tuple[int, int]) -> dict:
    """How often the labels were clipped into the env's box since ``before`` (``meta.json``'s
    ``clipped_labels``, with a warning when any was): a teacher wrapped without a clip records nothing."""
    if teacher.action_clip is None:
        return {}
    clipped, seen = (now - then for now, then in zip(_clip_counts(teacher), before, strict=True))
    fraction = clipped / max(seen, 1)
    if clipped:
        warnings.warn(
            f"the teacher's actions left the env's action box on {fraction:.1%} of the action entries collected: "
            "they are labelled clipped into it, as the env executes them (wrap_teacher(out_of_bounds='error') "
            "refuses such a teacher).",
            stacklevel=3,
        )
    return {"clipped_labels": fraction}


def _jsonable(key: NestedKey) -> str | list[str]:
    return list(key) if isinstance(key, tuple) else key
