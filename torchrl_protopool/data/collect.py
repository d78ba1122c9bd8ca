"""Collect a teacher dataset: run the teacher with a TorchRL collector and store its states."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType
from torchrl.modules import EGreedyModule
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.data.teacher_dataset import FORMAT, DatasetError, TeacherDataset, new_buffer
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["collect_teacher_dataset"]


def _shrink_frame(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W, 3] uint8 → [B, h, w, 3] uint8 (area average: no torchvision needed)."""
    x = pixels.permute(0, 3, 1, 2).float()
    return F.interpolate(x, size=size, mode="area").round().clamp(0, 255).byte().permute(0, 2, 3, 1)


class _EpisodeAssembler:
    """Cut the env streams of collector batches ([streams, T]) into complete episodes,
    numbered globally in the order they end, until ``target`` of them are complete; the
    unfinished tail of every stream waits for its next batch, and is dropped at the end."""

    def __init__(self, streams: int, target: int, sink: Callable[[TensorDictBase], None]) -> None:
        self.pending: list[TensorDictBase | None] = [None] * streams
        self.target, self.sink = target, sink
        self.returns: list[float] = []

    @property
    def complete(self) -> bool:
        return len(self.returns) >= self.target

    def add(self, batch: TensorDictBase) -> int:
        """Take one batch; returns how many episodes it completed."""
        before = len(self.returns)
        for i, rows in enumerate(batch.unbind(0)):
            start = 0
            for end in rows["next", "done"].reshape(-1).nonzero().reshape(-1).tolist():
                if self.complete:
                    return len(self.returns) - before
                part = rows[start : end + 1]
                episode = part if self.pending[i] is None else torch.cat([self.pending[i], part])
                self.pending[i], start = None, end + 1
                episode["episode"] = torch.full((len(episode),), len(self.returns), dtype=torch.long)
                episode["step"] = episode["step_count"].reshape(-1)
                self.returns.append(float(episode["next", "episode_reward"][-1]))
                self.sink(episode)
            if start < rows.shape[0]:
                tail = rows[start:]
                self.pending[i] = tail if self.pending[i] is None else torch.cat([self.pending[i], tail])
        return len(self.returns) - before


def collect_teacher_dataset(
    env: EnvBase | Callable[[], EnvBase],
    teacher: Teacher,
    episodes: int = 30,
    path: str | Path | None = None,
    *,
    exploration: str | float = "deterministic",
    frame_size: tuple[int, int] | None = None,
    max_frames: int = 1_000_000,
    frames_per_batch: int = 250,
    seed: int = 0,
    workers: int = 1,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> TeacherDataset:
    """Run the teacher with a :class:`~torchrl.collectors.Collector` and store its states.

    Args:
        env: a single (unbatched) env of the teacher, e.g. ``make_env("LunarLander-v3")``,
            or a picklable factory of one (needed with ``workers`` > 1); with ``frame_size``
            it must render ``"pixels"`` (``from_pixels=True``).
        teacher: the wrapped teacher.
        episodes: complete episodes to keep (the paper: 30).
        path: dataset folder; the dataset is saved there when given.

    Keyword Args:
        exploration: how the teacher acts: ``"deterministic"`` (mode / greedy, the default),
            ``"sample"`` (draws from its distribution), or a float epsilon for
            epsilon-greedy (the paper's Pong protocol: 0.0495). The stored label is always
            the teacher's deterministic answer.
        frame_size: (height, width) of a small frame stored per state for visualisation.
        max_frames: safety bound on collected states.
        frames_per_batch: collector batch size.
        seed: env and exploration seed.
        workers: env worker processes (TorchRL's ``MultiSyncCollector``, one env each). The
            kept episodes are the first ``episodes`` to end, whichever worker played them;
            ``episode`` numbers them in that order and ``step`` counts within each.
        ray_address: run the ``workers`` on a Ray cluster instead (TorchRL's
            ``RayCollector``, one remote collector per worker, 1 CPU each), e.g.
            ``"127.0.0.1:6379"`` or ``"auto"``; same dataset format.
        overwrite: replace a dataset already at ``path`` (otherwise a :class:`DatasetError`).
        progress: show a tqdm bar over episodes.

    Examples:
        >>> env = make_env("LunarLander-v3")
        >>> teacher = wrap_teacher(load_demo_teacher(env), env=env)
        >>> data = collect_teacher_dataset(env, teacher, episodes=2, path="/tmp/ll-data")
        >>> data.all_rows["latent"].shape[-1]
        64
    """
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}.")
    streams = max(workers, 1)
    if (workers > 1 or ray_address is not None) and isinstance(env, EnvBase):
        raise ValueError(
            "with workers > 1 or ray_address, pass a picklable env factory (e.g. functools.partial(make_env, name))."
        )
    probe = env if isinstance(env, EnvBase) else env()
    if probe.batch_size != torch.Size([]):
        raise ValueError(f"collect_teacher_dataset needs an unbatched env, got batch_size {tuple(probe.batch_size)}.")
    policy: TensorDictModuleBase = teacher.actor
    exploration_type = ExplorationType.DETERMINISTIC
    if exploration == "sample":
        exploration_type = ExplorationType.RANDOM
    elif isinstance(exploration, float):
        if not teacher.discrete:
            raise ValueError("epsilon-greedy exploration needs a discrete teacher.")
        greedy = EGreedyModule(teacher.action_spec, eps_init=exploration, eps_end=exploration)
        policy, exploration_type = TensorDictSequential(teacher.actor, greedy), ExplorationType.RANDOM
    elif exploration != "deterministic":
        raise ValueError(f"exploration must be 'deterministic', 'sample' or a float epsilon, got {exploration!r}.")
    if path is not None and (Path(path) / "meta.json").exists() and not overwrite:
        raise DatasetError(f"{path} already holds a teacher dataset: load it, or pass overwrite=True.")
    scratch = Path(path) / ".scratch" if path is not None else None
    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)  # left by an interrupted collection
    torch.manual_seed(seed)
    common = {"total_frames": max_frames, "exploration_type": exploration_type}
    if ray_address is not None or workers > 1:
        probe.close()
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
                [env] * workers,
                policy,
                frames_per_batch=frames_per_batch * workers,
                cat_results="stack",
                auto_register_policy_transforms=False,
                **common,
            )
        collector.set_seed(seed)
    else:
        probe.set_seed(seed)
        collector = Collector(
            probe, policy, frames_per_batch=frames_per_batch, auto_register_policy_transforms=False, **common
        )
    buffer = new_buffer(max_frames, scratch, 32)
    stored = [*teacher.in_keys, teacher.latent_key, teacher.teacher_action_key, keys.ACTION, keys.EPISODE, keys.STEP]
    stored += [("next", "reward")]
    stored += [teacher.teacher_logits_key] if teacher.logits_key is not None else []
    stored += [keys.FRAME] if frame_size is not None else []

    def store(episode: TensorDictBase) -> None:
        teacher.label(episode)
        if frame_size is not None:
            episode[keys.FRAME] = _shrink_frame(episode["pixels"], frame_size)
        buffer.extend(episode.select(*stored))

    assembler = _EpisodeAssembler(streams, episodes, store)
    bar = tqdm(total=episodes, desc="collect", unit="ep", disable=not progress)
    for batch in collector:
        bar.update(assembler.add(batch if batch.batch_dims == 2 else batch.unsqueeze(0)))
        if assembler.complete:
            break
    collector.shutdown()
    bar.close()
    returns = assembler.returns
    if len(returns) < episodes:
        raise RuntimeError(
            f"only {len(returns)} of {episodes} teacher episodes ended within max_frames={max_frames}: "
            "raise max_frames or check that the env terminates."
        )
    if path is not None:
        shutil.rmtree(Path(path) / "buffer", ignore_errors=True)
    dataset = _compact(buffer, teacher, returns, exploration, seed, Path(path) if path is not None else None)
    if path is not None:
        dataset.save(path)
        shutil.rmtree(scratch, ignore_errors=True)
    return dataset


def _compact(
    buffer: TensorDictReplayBuffer,
    teacher: Teacher,
    returns: list[float],
    exploration: str | float,
    seed: int,
    path: Path | None,
) -> TeacherDataset:
    """Copy the rows into a buffer of exactly their size (the scratch one is sized for
    ``max_frames``), chunk by chunk; with ``path``, the buffer's files are written where
    the dataset is saved (so saving copies nothing and no copy sits in RAM)."""
    size = len(buffer)
    final = new_buffer(size, path / "buffer" / "storage" if path is not None else None, 32)
    for _, chunk in TeacherDataset(buffer, {"size": size}).iter_chunks():
        final.extend(chunk)
    latent_key = teacher.latent_key
    meta = {
        "format": FORMAT,
        "size": size,
        "episodes": len(returns),
        "teacher_returns": returns,
        "latent_key": _jsonable(latent_key),
        "latent_dim": teacher.latent_dim,
        "discrete": teacher.discrete,
        "num_actions": teacher.num_actions,
        "has_logits": teacher.logits_key is not None,
        "label_key": _jsonable(teacher.teacher_action_key),
        "logits_key": _jsonable(teacher.teacher_logits_key),
        "exploration": exploration,
        "seed": seed,
    }
    return TeacherDataset(final, meta)


def _jsonable(key: NestedKey) -> str | list[str]:
    return list(key) if isinstance(key, tuple) else key
