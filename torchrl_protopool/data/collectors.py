"""The TorchRL collectors of a collection, the policy they run, and the whole episodes cut
from their output.

:func:`acting_policy` is the teacher acting as asked (its mode or a draw, epsilon-greedy or
not); :func:`local_collector` runs it in this process on one env or on ``num_envs`` stepping
together (:mod:`~torchrl_protopool.data.vector_envs`), :func:`worker_collector` on env worker
processes (``MultiSyncCollector``) or Ray actors (``RayCollector``); :func:`whole_episodes`
turns either's batches into complete episodes.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from collections.abc import Callable, Collection, Iterable, Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule

from torchrl_protopool.data.frames import framed
from torchrl_protopool.data.vector_envs import DirectCollector, EpisodeBudget, batched_env, direct_collector
from torchrl_protopool.modules.teacher import Teacher

__all__ = ["acting_policy", "local_collector", "whole_episodes", "worker_collector"]

#: the fewest steps each of ``num_envs`` > 1 envs takes per collector batch: every batch costs
#: the collector a fixed overhead, which longer batches share
_MIN_ENV_STEPS = 32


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


def acting_policy(
    teacher: Teacher, exploration_type: ExplorationType, epsilon: float
) -> tuple[TensorDictModuleBase, ExplorationType]:
    """The policy the collector runs, and the exploration type to run it under."""
    if epsilon == 0:
        return teacher.actor, exploration_type
    greedy = EGreedyModule(teacher.action_spec, eps_init=epsilon, eps_end=epsilon)
    actor = teacher.actor if exploration_type is ExplorationType.RANDOM else _ActingAs(teacher.actor, exploration_type)
    return TensorDictSequential(actor, greedy), ExplorationType.RANDOM  # EGreedyModule only acts under RANDOM


def local_collector(
    env: EnvBase | Callable[[], EnvBase],
    probe: EnvBase,
    policy: TensorDictModuleBase,
    frames_per_batch: int,
    seed: int,
    num_envs: int,
    frame_size: tuple[int, int] | None,
    common: dict,
    budget: EpisodeBudget,
) -> Collector | DirectCollector:
    """In this process: one env, whose collector yields whole trajectories, or ``num_envs``
    stepping together within ``budget``, whose collector yields ``[num_envs, T]`` batches: a
    :class:`~torchrl_protopool.data.vector_envs.DirectCollector` where it applies (only the
    counters and frames, deterministic acting: the same batches, faster), else TorchRL's."""
    if num_envs == 1:
        single = framed(probe, frame_size)
        single.set_seed(seed)
        return Collector(
            single,
            policy,
            frames_per_batch=frames_per_batch,
            auto_register_policy_transforms=False,
            trajs_per_batch=1,  # each complete trajectory as soon as it ends
            traj_format="cat",  # unpadded: no mask to apply
            **common,
        )
    batched = batched_env(env, probe, num_envs, budget, frame_size)
    batched.set_seed(seed)
    steps = max(math.ceil(frames_per_batch / num_envs), _MIN_ENV_STEPS)
    batch = num_envs * steps
    # a whole number of batches: the collector would otherwise warn that it rounds up
    total = math.ceil(common["total_frames"] / batch) * batch
    if common["exploration_type"] is ExplorationType.DETERMINISTIC:
        direct = direct_collector(batched, policy, steps, total // batch, common["policy_device"])
        if direct is not None:
            return direct
    return Collector(
        batched,
        policy,
        frames_per_batch=batch,
        auto_register_policy_transforms=False,
        **{**common, "total_frames": total},
    )


def worker_collector(
    env: Callable[[], EnvBase],
    probe: EnvBase,
    policy: TensorDictModuleBase,
    frames_per_batch: int,
    seed: int,
    workers: int,
    ray_address: str | None,
    common: dict,
) -> BaseCollector:
    """``workers`` env processes (or Ray actors), one env each: ``[workers, T]`` batches."""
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


def whole_episodes(
    batches: Iterable[TensorDictBase], whole: bool, by_time: bool = False, idle: Collection[int] = ()
) -> Iterator[TensorDictBase]:
    """Complete episodes. ``whole``: each batch is one already; otherwise cut ``[streams, T]``
    batches at ``("next", "done")``, holding each stream's unfinished parts for its next batch
    (in-flight episodes are never yielded). Within a batch, stream by stream, or with
    ``by_time`` in the order they end (on the same step: by stream), as envs stepping
    together end them. The rows of the streams in ``idle``
    (:class:`~torchrl_protopool.data.vector_envs.Budgeted` envs that begin no more episodes)
    after their last episode are dropped after each batch.

    Each batch is cut with one ``split`` of its stream-major rows and each episode is
    concatenated once, when it ends, rather than indexing and concatenating stream by
    stream on every batch."""
    if whole:
        yield from batches
        return
    pending: dict[int, list[TensorDictBase]] = defaultdict(list)
    for batch in batches:
        batch = batch if batch.batch_dims == 2 else batch.unsqueeze(0)
        steps = batch.shape[1]
        done = batch["next", "done"].reshape(-1)
        ends = set((done.nonzero().squeeze(-1) + 1).tolist())  # flat row after each end
        bounds = sorted(ends | set(range(0, done.numel() + 1, steps)))
        parts = batch.reshape(-1).split([b - a for a, b in itertools.pairwise(bounds)])
        ended = []
        for start, stop, part in zip(bounds[:-1], bounds[1:], parts, strict=True):
            stream = start // steps
            pending[stream].append(part)
            if stop in ends:
                order = ((stop - 1) % steps, stream) if by_time else (stream, (stop - 1) % steps)
                ended.append((order, _joined(pending.pop(stream))))
        for stream in idle:
            pending.pop(stream, None)
        yield from (episode for _, episode in sorted(ended, key=lambda item: item[0]))


def _joined(parts: list[TensorDictBase]) -> TensorDictBase:
    return parts[0] if len(parts) == 1 else torch.cat(parts)
