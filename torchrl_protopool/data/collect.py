"""Collect a teacher dataset: run the teacher with a TorchRL collector and store its states.

The pipeline, one function each: check the request (:func:`_acting_mode`,
:func:`_checked_env`), build the acting policy (:func:`_acting_policy`) and the collector
(:func:`_make_collector`), cut its output into whole episodes (:func:`_episodes`) and
store them in a growing scratch buffer (:class:`_ScratchRows`), then compact the rows into
a buffer of exactly their size and save it (:func:`_compact`).
"""

from __future__ import annotations

import math
import shutil
import warnings
from collections.abc import Callable, Iterable, Iterator
from itertools import islice
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.data.teacher_dataset import FORMAT, DatasetError, TeacherDataset, new_buffer
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import isolated_rng

__all__ = ["collect_teacher_dataset"]

#: the two ways a teacher acts, as ``meta.json`` names them
_MODES = {ExplorationType.DETERMINISTIC: "deterministic", ExplorationType.RANDOM: "random"}


def _shrink_frame(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W, 3] uint8 → [B, h, w, 3] uint8 (area average: no torchvision needed)."""
    x = pixels.permute(0, 3, 1, 2).float()
    return F.interpolate(x, size=size, mode="area").round().clamp(0, 255).byte().permute(0, 2, 3, 1)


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
    workers: int = 1,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    exploration: str | float | None = None,
) -> TeacherDataset:
    """Run the teacher with a TorchRL collector and store the states of its complete episodes.

    The kept episodes are the first ``episodes`` to end, numbered in that order by the
    ``episode`` column (``step`` counts from 0 within each). With one env, TorchRL's
    :class:`~torchrl.collectors.Collector` assembles them itself (``trajs_per_batch=1``,
    ``traj_format="cat"``: each whole trajectory, unpadded, as soon as it ends; checked to
    give bit-identical rows to cutting its fixed-size batches). With ``workers`` > 1 the
    worker batches are cut here instead: TorchRL numbers the workers' trajectories from a
    shared pool in the order they *start*, as the workers race for it, so its trajectories
    come in an order that changes from run to run; cutting each worker's stream keeps the
    dataset the same for a seed. Nothing drawn from torch's global generator is left
    changed: the collection runs on it seeded with ``seed`` and restores it afterwards.

    Args:
        env: a single (unbatched) env of the teacher, e.g. ``make_env("LunarLander-v3")``,
            or a picklable factory of one (needed with ``workers`` > 1); with ``frame_size``
            it must render ``"pixels"`` (``from_pixels=True``).
        teacher: the wrapped teacher.
        episodes: complete episodes to keep (the paper: 30).
        path: dataset folder; the dataset is saved there when given.
        exploration_type: how the teacher picks its action: ``ExplorationType.DETERMINISTIC``
            (its mode / greedy action) or ``ExplorationType.RANDOM`` (a draw from its
            distribution). The stored label is always the teacher's deterministic answer.
        epsilon: with a discrete teacher, the probability of executing a uniformly random
            action instead (TorchRL's ``EGreedyModule``; the paper's Pong protocol: 0.0495).
        frame_size: (height, width) of a small frame stored per state for visualisation.
        max_frames: safety bound on collected states (the scratch buffer grows with the
            rows actually kept, it is not allocated at this size).
        frames_per_batch: collector batch size (per worker).
        seed: env and exploration seed.
        workers: env worker processes (TorchRL's ``MultiSyncCollector``, one env each).
        ray_address: run the ``workers`` on a Ray cluster instead (TorchRL's
            ``RayCollector``, one remote collector per worker, 1 CPU each), e.g.
            ``"127.0.0.1:6379"`` or ``"auto"``; same dataset format.
        overwrite: replace a dataset already at ``path`` (otherwise a :class:`DatasetError`).
        progress: show a tqdm bar over episodes.
        exploration: deprecated: ``"deterministic"``, ``"sample"`` or a float epsilon; use
            ``exploration_type`` and ``epsilon``.

    Raises:
        ValueError: an invalid request (see the arguments).
        DatasetError: ``path`` holds a dataset and ``overwrite`` is not set.
        RuntimeError: fewer than ``episodes`` episodes ended within ``max_frames`` states.

    Examples:
        >>> env = make_env("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> data = collect_teacher_dataset(env, teacher, episodes=2, path="/tmp/ll-data")
        >>> data.all_rows["latent"].shape[-1]
        64
        >>> noisy = collect_teacher_dataset(env, teacher, 2, epsilon=0.05, seed=1)  # epsilon-greedy
        >>> noisy.meta["exploration_type"], noisy.meta["epsilon"]
        ('deterministic', 0.05)
    """
    exploration_type, epsilon = _acting_mode(exploration_type, epsilon, exploration, teacher)
    probe = _checked_env(env, episodes, workers, ray_address, path, overwrite)
    policy, collector_mode = _acting_policy(teacher, exploration_type, epsilon)
    scratch = Path(path) / ".scratch" if path is not None else None
    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)  # left by an interrupted collection
    rows, returns = _ScratchRows(scratch, episodes), []
    try:
        with isolated_rng(seed):
            collector = _make_collector(
                env, probe, policy, collector_mode, frames_per_batch, max_frames, seed, workers, ray_address
            )
            try:
                stream = _episodes(collector, whole=workers <= 1 and ray_address is None)
                for index, episode in enumerate(tqdm(islice(stream, episodes), total=episodes, disable=not progress)):
                    returns.append(float(episode["next", "episode_reward"][-1]))
                    rows.extend(_labelled(episode, index, teacher, frame_size))
            finally:
                collector.shutdown()
        if len(returns) < episodes:
            raise RuntimeError(
                f"only {len(returns)} of {episodes} teacher episodes ended within max_frames={max_frames}: "
                "raise max_frames or check that the env terminates."
            )
        if path is not None:
            shutil.rmtree(Path(path) / "buffer", ignore_errors=True)
        meta = _meta(teacher, len(rows), returns, exploration_type, epsilon, seed)
        dataset = _compact(rows.buffer, meta, Path(path) if path is not None else None)
        if path is not None:
            dataset.save(path)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    return dataset


def _acting_mode(
    exploration_type: ExplorationType, epsilon: float, exploration: str | float | None, teacher: Teacher
) -> tuple[ExplorationType, float]:
    """Check how the teacher acts; map the deprecated ``exploration`` onto the new pair."""
    if exploration is not None:
        if exploration_type is not ExplorationType.DETERMINISTIC or epsilon != 0.0:
            raise ValueError("pass exploration_type/epsilon or the deprecated exploration, not both.")
        warnings.warn(
            "collect_teacher_dataset(exploration=) is deprecated: use exploration_type= and epsilon=",
            DeprecationWarning,
            stacklevel=3,
        )
        if exploration == "sample":
            exploration_type = ExplorationType.RANDOM
        elif isinstance(exploration, (int, float)) and not isinstance(exploration, bool):
            epsilon = float(exploration)
        elif exploration != "deterministic":
            raise ValueError(f"exploration must be 'deterministic', 'sample' or a float epsilon, got {exploration!r}.")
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
    workers: int,
    ray_address: str | None,
    path: str | Path | None,
    overwrite: bool,
) -> EnvBase:
    """Check the request; returns the env itself, or one made by the factory to look at."""
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}.")
    if (workers > 1 or ray_address is not None) and isinstance(env, EnvBase):
        raise ValueError(
            "with workers > 1 or ray_address, pass a picklable env factory (e.g. functools.partial(make_env, name))."
        )
    if path is not None and (Path(path) / "meta.json").exists() and not overwrite:
        raise DatasetError(f"{path} already holds a teacher dataset: load it, or pass overwrite=True.")
    probe = env if isinstance(env, EnvBase) else env()
    if probe.batch_size != torch.Size([]):
        raise ValueError(f"collect_teacher_dataset needs an unbatched env, got batch_size {tuple(probe.batch_size)}.")
    return probe


class _ActingAs(TensorDictModuleBase):
    """``module`` run under ``exploration_type`` whatever the caller's: the collector runs
    RANDOM so that the ``EGreedyModule`` after it acts, while the teacher keeps its mode."""

    def __init__(self, module: TensorDictModuleBase, exploration_type: ExplorationType) -> None:
        super().__init__()
        self.module, self.exploration_type = module, exploration_type
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_exploration_type(self.exploration_type):
            return self.module(tensordict)


def _acting_policy(
    teacher: Teacher, exploration_type: ExplorationType, epsilon: float
) -> tuple[TensorDictModuleBase, ExplorationType]:
    """The policy the collector runs, and the exploration type to run it under."""
    if epsilon == 0:
        return teacher.actor, exploration_type
    greedy = EGreedyModule(teacher.action_spec, eps_init=epsilon, eps_end=epsilon)
    actor = teacher.actor if exploration_type is ExplorationType.RANDOM else _ActingAs(teacher.actor, exploration_type)
    return TensorDictSequential(actor, greedy), ExplorationType.RANDOM  # EGreedyModule only acts under RANDOM


def _make_collector(
    env: EnvBase | Callable[[], EnvBase],
    probe: EnvBase,
    policy: TensorDictModuleBase,
    exploration_type: ExplorationType,
    frames_per_batch: int,
    max_frames: int,
    seed: int,
    workers: int,
    ray_address: str | None,
) -> BaseCollector:
    """One env: a ``Collector`` yielding whole trajectories; workers: ``[workers, T]`` batches."""
    common = {"total_frames": max_frames, "exploration_type": exploration_type}
    if ray_address is None and workers <= 1:
        probe.set_seed(seed)
        return Collector(
            probe,
            policy,
            frames_per_batch=frames_per_batch,
            auto_register_policy_transforms=False,
            trajs_per_batch=1,  # each complete trajectory as soon as it ends
            traj_format="cat",  # unpadded: no mask to apply
            **common,
        )
    probe.close()  # only looked at: the workers make their own envs
    streams = max(workers, 1)
    if ray_address is not None:
        from torchrl.collectors.distributed import RayCollector  # needs ray

        collector = RayCollector(
            [env] * streams,
            policy,
            frames_per_batch=frames_per_batch * streams,
            sync=True,  # one batch per worker, stacked: [workers, T]
            ray_init_config={"address": ray_address},
            remote_configs={"num_cpus": 1, "num_gpus": 0},
            **common,
        )
    else:
        collector = MultiSyncCollector(
            [env] * streams,
            policy,
            frames_per_batch=frames_per_batch * streams,
            cat_results="stack",
            auto_register_policy_transforms=False,
            **common,
        )
    collector.set_seed(seed)
    return collector


def _episodes(batches: Iterable[TensorDictBase], whole: bool) -> Iterator[TensorDictBase]:
    """Complete episodes in the order they end. ``whole``: each batch is one already;
    otherwise cut ``[streams, T]`` batches at ``("next", "done")``, holding each stream's
    unfinished tail for its next batch (in-flight episodes are never yielded)."""
    if whole:
        yield from batches
        return
    pending: dict[int, TensorDictBase] = {}
    for batch in batches:
        for i, rows in enumerate((batch if batch.batch_dims == 2 else batch.unsqueeze(0)).unbind(0)):
            start = 0
            for end in rows["next", "done"].reshape(-1).nonzero().reshape(-1).tolist():
                part = rows[start : end + 1]
                yield torch.cat([pending.pop(i), part]) if i in pending else part
                start = end + 1
            if start < rows.shape[0]:
                pending[i] = torch.cat([pending[i], rows[start:]]) if i in pending else rows[start:]


def _labelled(
    episode: TensorDictBase, index: int, teacher: Teacher, frame_size: tuple[int, int] | None
) -> TensorDictBase:
    """The stored entries of one episode: numbered, labelled by the teacher, framed."""
    episode[keys.EPISODE] = torch.full((len(episode),), index, dtype=torch.long)
    episode[keys.STEP] = episode["step_count"].reshape(-1)
    teacher.label(episode)
    stored = [*teacher.in_keys, teacher.latent_key, teacher.teacher_action_key, keys.ACTION, keys.EPISODE, keys.STEP]
    stored += [("next", "reward")]
    stored += [teacher.teacher_logits_key] if teacher.logits_key is not None else []
    if frame_size is not None:
        episode[keys.FRAME] = _shrink_frame(episode["pixels"], frame_size)
        stored.append(keys.FRAME)
    return episode.select(*stored)


class _ScratchRows:
    """The rows kept so far, in a memory-mapped buffer sized from the request: room for
    ``episodes`` × the first episode's length (+25 %) at first, then twice the capacity
    whenever it is full (the rows are copied over, the old files deleted), so a run
    allocates about the rows it keeps rather than ``max_frames``.

    Args:
        folder: where the buffers' files go (one subfolder per size), or ``None`` for a
            temporary folder.
        episodes: the episodes the run keeps (for the first estimate).
    """

    def __init__(self, folder: Path | None, episodes: int) -> None:
        self.folder, self.episodes = folder, episodes
        self.buffer: TensorDictReplayBuffer | None = None
        self.capacity, self._grown = 0, 0

    def __len__(self) -> int:
        return 0 if self.buffer is None else len(self.buffer)

    def extend(self, rows: TensorDictBase) -> None:
        needed = len(self) + len(rows)
        if needed > self.capacity:
            estimate = math.ceil(1.25 * self.episodes * len(rows)) if self.buffer is None else 2 * self.capacity
            self._grow(max(needed, estimate))
        self.buffer.extend(rows)

    def _grow(self, capacity: int) -> None:
        old, old_dir = self.buffer, self._dir()
        self._grown += 1
        self.buffer, self.capacity = new_buffer(capacity, self._dir(), 32), capacity
        if old is not None:
            for _, chunk in TeacherDataset(old, {"size": len(old)}).iter_chunks():
                self.buffer.extend(chunk)
            del old
            if old_dir is not None:
                shutil.rmtree(old_dir, ignore_errors=True)

    def _dir(self) -> Path | None:
        return self.folder / f"rows-{self._grown}" if self.folder is not None and self._grown else None


def _compact(buffer: TensorDictReplayBuffer, meta: dict, path: Path | None) -> TeacherDataset:
    """Copy the rows into a buffer of exactly their size, chunk by chunk; with ``path``,
    the buffer's files are written where the dataset is saved (so saving copies nothing
    and no copy sits in RAM)."""
    size = len(buffer)
    final = new_buffer(size, path / "buffer" / "storage" if path is not None else None, 32)
    for _, chunk in TeacherDataset(buffer, {"size": size}).iter_chunks():
        final.extend(chunk)
    return TeacherDataset(final, meta)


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


def _jsonable(key: NestedKey) -> str | list[str]:
    return list(key) if isinstance(key, tuple) else key
