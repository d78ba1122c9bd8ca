"""Collect a teacher dataset: run the teacher with a TorchRL collector and store its states.

The pipeline, one function each: check the request (:func:`_acting_mode`,
:func:`_checked_env`), build the acting policy (:func:`_acting_policy`), the env(s) (one,
``num_envs`` stepping together: :func:`_batched_env`, beginning only the episodes kept:
:class:`_Budgeted`; frames shrunk on every step: :class:`_ShrinkPixels`) and the collector
(:func:`_local_collector`, :func:`_worker_collector`), cut its output into
whole episodes (:func:`_episodes`) and store them in a growing scratch buffer
(:class:`_ScratchRows`), then compact the rows into a buffer of exactly their size and
save it (:func:`_compact`).
"""

from __future__ import annotations

import functools
import itertools
import math
import shutil
from collections import defaultdict
from collections.abc import Callable, Collection, Iterable, Iterator
from itertools import islice
from pathlib import Path

import gymnasium
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector, Collector, MultiSyncCollector
from torchrl.data import Bounded, Composite, TensorDictReplayBuffer
from torchrl.envs import (
    EnvBase,
    ExplorationType,
    GymEnv,
    GymWrapper,
    SerialEnv,
    Transform,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.modules import EGreedyModule
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.data.format import FORMAT, DatasetError
from torchrl_protopool.data.storage import ensure_room, new_buffer
from torchrl_protopool.data.teacher_dataset import TeacherDataset
from torchrl_protopool.envs import keep_num_threads
from torchrl_protopool.modules.teacher import Teacher
from torchrl_protopool.seeding import isolated_rng

__all__ = ["collect_teacher_dataset"]

#: the two ways a teacher acts, as ``meta.json`` names them
_MODES = {ExplorationType.DETERMINISTIC: "deterministic", ExplorationType.RANDOM: "random"}
#: the fewest steps each of ``num_envs`` > 1 envs takes per collector batch: every batch costs
#: the collector a fixed overhead, which longer batches share
_MIN_ENV_STEPS = 32
#: envs to step together by default (``protopool collect``, the demo) without frames, and with
#: them (rendering makes each step dearer, so fewer envs pay off); ``benchmarks/collect_speed.py``
#: measures the choice
BATCHED_ENVS, FRAMED_ENVS = 128, 8
#: where a TorchRL env built with ``from_pixels=True`` puts its rendered frame
_PIXELS = "pixels"


def _area_interpolate(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W, C] uint8 → [B, h, w, C] uint8 by ``F.interpolate(mode="area")``, any sizes."""
    x = F.interpolate(pixels.permute(0, 3, 1, 2).float(), size=size, mode="area")
    return x.round().clamp(0, 255).byte().permute(0, 2, 3, 1)


def _shrink_frame(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W, C] uint8 → [B, h, w, C] uint8, each pixel the rounded mean of its area
    (``F.interpolate(mode="area")``'s values; no torchvision needed). Where ``size`` divides
    the frame, the rows of each block are summed in int16 and its columns by one matmul, which
    is faster than ``F.interpolate`` and gives the same bytes."""
    batch, height, width, channels = pixels.shape
    (h, w), (fh, fw) = size, (height // size[0], width // size[1])
    if (h * fh, w * fw) != (height, width):
        return _area_interpolate(pixels, size)
    blocks = pixels.reshape(batch, h, fh, width * channels)
    rows = blocks[:, :, 0].to(torch.int16 if fh <= 128 else torch.int32)  # sums ≤ 255 · fh
    for i in range(1, fh):
        rows += blocks[:, :, i]
    columns = torch.eye(channels).repeat(fw, 1)  # sums the fw pixels of each channel
    sums = rows.reshape(-1, fw * channels).float() @ columns
    return (sums / (fh * fw)).round().to(torch.uint8).reshape(batch, h, w, channels)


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
    ``workers``. The same arguments and seed give the same dataset; each ``num_envs`` or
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
    probe = _checked_env(env, episodes, num_envs, workers, ray_address, frame_size, path, overwrite)
    device = _teacher_device(teacher, device)
    policy, collector_mode = _acting_policy(teacher, exploration_type, epsilon)
    num_envs = min(num_envs, episodes)  # an env more than the episodes asked would only play unkept ones
    made = path is not None and not Path(path).exists()  # a folder this call makes, gone again if it fails
    scratch = Path(path) / ".scratch" if path is not None else None
    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)  # left by an interrupted collection
    rows = _ScratchRows(scratch, episodes)
    try:
        with isolated_rng(seed):
            common = {
                "total_frames": max_frames,
                "exploration_type": collector_mode,
                **{"policy_device": device, "env_device": "cpu", "storing_device": "cpu"},
            }
            remote = workers > 1 or ray_address is not None
            budget = _EpisodeBudget(episodes)  # the in-process vector env's (not the workers')
            if remote:
                framed = _framed_factory(env, frame_size)
                collector = _worker_collector(
                    framed, probe, policy, frames_per_batch, seed, workers, ray_address, common
                )
            else:
                collector = _local_collector(
                    env, probe, policy, frames_per_batch, seed, num_envs, frame_size, common, budget
                )
            stream = _episodes(collector, whole=not remote and num_envs == 1, by_time=num_envs > 1, idle=budget.idle)
            returns = _gather(collector, stream, episodes, rows, teacher, frame_size, progress)
        if len(returns) < episodes:
            raise RuntimeError(
                f"only {len(returns)} of {episodes} teacher episodes ended within max_frames={max_frames}: "
                "raise max_frames or check that the env terminates."
            )
        meta = _meta(teacher, len(rows), returns, exploration_type, epsilon, seed)
        meta.update(num_envs=num_envs, workers=workers)  # each count keeps other episodes for a seed
        return _saved(rows, meta, path, scratch)
    except BaseException:
        if made:
            shutil.rmtree(path, ignore_errors=True)  # no half-made dataset folder is left
        raise
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _gather(
    collector: BaseCollector,
    stream: Iterator[TensorDictBase],
    episodes: int,
    rows: _ScratchRows,
    teacher: Teacher,
    frame_size: tuple[int, int] | None,
    progress: bool,
) -> list[float]:
    """Store the first ``episodes`` episodes of ``stream`` in ``rows``, labelled a few thousand
    rows at a time; their returns. Shuts the collector down, however it ends."""
    returns, waiting = [], []  # waiting: ended episodes, labelled and stored together
    try:
        for index, episode in enumerate(tqdm(islice(stream, episodes), total=episodes, disable=not progress)):
            returns.append(float(episode["next", "episode_reward"][-1]))
            waiting.append(_numbered(episode, index))
            if sum(len(e) for e in waiting) >= _LABEL_ROWS:
                _store(rows, waiting, teacher, frame_size)
        _store(rows, waiting, teacher, frame_size)
    finally:
        with keep_num_threads():  # closing a SerialEnv or the workers resets torch's thread count
            collector.shutdown()
    return returns


def _saved(rows: _ScratchRows, meta: dict, path: str | Path | None, scratch: Path | None) -> TeacherDataset:
    """The collected rows as a compact dataset, saved at ``path`` when given.

    Replacing a dataset (``overwrite``): the new rows are built aside and ``save()`` swaps them
    in with their meta.json, so a collection killed before the swap leaves the old one whole."""
    replacing = path is not None and (Path(path) / "meta.json").exists()
    if path is not None and not replacing:
        shutil.rmtree(Path(path) / "buffer", ignore_errors=True)  # the rows of a killed collection
    where = scratch / "new" if replacing else (Path(path) if path is not None else None)
    dataset = _compact(rows.buffer, meta, where)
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
    if frame_size is not None and _PIXELS not in probe.observation_spec.keys():
        raise ValueError(f"frame_size needs an env that renders {_PIXELS!r}, e.g. make_env(name, from_pixels=True).")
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


def _local_collector(
    env: EnvBase | Callable[[], EnvBase],
    probe: EnvBase,
    policy: TensorDictModuleBase,
    frames_per_batch: int,
    seed: int,
    num_envs: int,
    frame_size: tuple[int, int] | None,
    common: dict,
    budget: _EpisodeBudget,
) -> Collector:
    """In this process: one env, whose collector yields whole trajectories, or ``num_envs``
    stepping together within ``budget``, whose collector yields ``[num_envs, T]`` batches."""
    if num_envs == 1:
        single = _framed(probe, frame_size)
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
    batched = _framed(_batched_env(env, probe, num_envs, budget), frame_size)
    batched.set_seed(seed)
    batch = num_envs * max(math.ceil(frames_per_batch / num_envs), _MIN_ENV_STEPS)
    # a whole number of batches: the collector would otherwise warn that it rounds up
    total = math.ceil(common["total_frames"] / batch) * batch
    return Collector(
        batched,
        policy,
        frames_per_batch=batch,
        auto_register_policy_transforms=False,
        **{**common, "total_frames": total},
    )


def _worker_collector(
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


def _batched_env(factory: Callable[[], EnvBase], probe: EnvBase, n: int, budget: _EpisodeBudget) -> EnvBase:
    """``n`` of the factory's envs stepping together in this process (batch size ``[n]``):
    gymnasium's ``SyncVectorEnv`` where :func:`_gym_vector_env` can build it (its envs
    begin no more episodes than ``budget`` allows), else TorchRL's ``SerialEnv`` (every env
    kind; each sub-env keeps its TorchRL wrapper's per-step cost, so it gains less; it has
    no budget: its envs play on until the collection stops)."""
    vector = _gym_vector_env(probe, n, budget)
    probe.close()  # only looked at
    return vector if vector is not None else SerialEnv(n, factory)


def _gym_vector_env(probe: EnvBase, n: int, budget: _EpisodeBudget) -> EnvBase | None:
    """``n`` copies of the probe's gymnasium env in one in-process ``SyncVectorEnv``, under a
    TorchRL ``GymWrapper`` and a copy of the probe's transforms, each copy
    :class:`_Budgeted` by ``budget``. ``None`` where the copies might differ from the probe: the env is
    not a plain ``GymEnv``/``GymWrapper`` of a gymnasium env, repeats actions in the
    wrapper, holds a gym wrapper that ``gymnasium.make(spec)`` cannot rebuild or would drop,
    or the vector env's specs differ."""
    base = probe.base_env if isinstance(probe, TransformedEnv) else probe
    if type(base) not in (GymEnv, GymWrapper) or base.wrapper_frame_skip != 1:
        return None
    # GymWrapper keeps its gymnasium env and action encoding private, with no public accessor
    # (pinned by tests/test_dataset_storage.py::test_the_private_fields_of_torchrl_gym_wrapper_that_collection_reads)
    made = base._env
    if not isinstance(made, gymnasium.Env) or made.spec is None:
        return None
    spec = made.spec
    try:
        remade = gymnasium.make(spec)
    except (ValueError, TypeError, gymnasium.error.Error):  # e.g. a wrapper without its constructor arguments
        return None
    same_wrappers = _wrapper_types(remade) == _wrapper_types(made)
    remade.close()
    if not same_wrappers:
        return None
    # DISABLED: TorchRL resets the envs that ended, as it does its own batched envs (NEXT_STEP it refuses)
    makers = [functools.partial(_Budgeted.make, spec, budget, i) for i in range(n)]
    vector = gymnasium.vector.SyncVectorEnv(makers, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    env = GymWrapper(vector, categorical_action_encoding=base._categorical_action_encoding, device=base.device)
    if isinstance(probe, TransformedEnv):
        env = TransformedEnv(env, probe.transform.clone())
    per_env = (probe.output_spec.expand(n), probe.input_spec.expand(n))
    if (env.output_spec, env.input_spec) != per_env:
        env.close()
        return None
    return env


class _EpisodeBudget:
    """The episodes the envs of one vector env may still begin, shared by their
    :class:`_Budgeted` wrappers, and the envs that may begin no more (idle).

    Args:
        episodes: the episodes the collection keeps.
    """

    def __init__(self, episodes: int) -> None:
        self.left = episodes
        self.idle: set[int] = set()


class _Budgeted(gymnasium.Wrapper):
    """Sub-env ``index`` of a vector env that plays exactly the ``budget``'s episodes: a reset
    after its episode ended begins a new one while the budget lasts; otherwise the env turns
    idle, and its steps neither step nor render it, return its last observation and never
    end. Every episode begun then ends and is kept: none is played (and rendered) only to be
    dropped, and long episodes are not under-represented, as they are when the episodes kept
    are the first to end (those still running when the last kept one ends are the longer ones).
    A reset before the episode took a step (TorchRL seeds, then the collector resets) begins
    none."""

    def __init__(self, env: gymnasium.Env, budget: _EpisodeBudget, index: int) -> None:
        super().__init__(env)
        self.budget, self.index = budget, index
        self.running = False  # an episode begun that has not ended
        self.obs = None

    @classmethod
    def make(cls, spec: gymnasium.envs.registration.EnvSpec, budget: _EpisodeBudget, index: int) -> _Budgeted:
        return cls(gymnasium.make(spec), budget, index)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple:
        if not self.running:
            if self.budget.left == 0:
                self.budget.idle.add(self.index)
                return self.obs, {}
            self.budget.left -= 1
            self.running = True
        self.obs, info = self.env.reset(seed=seed, options=options)
        return self.obs, info

    def step(self, action: object) -> tuple:
        if self.index in self.budget.idle:
            return self.obs, 0.0, False, False, {}
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.running = not (terminated or truncated)
        return self.obs, reward, terminated, truncated, info


def _wrapper_types(env: gymnasium.Env) -> list[type]:
    """The classes of a gymnasium env's wrappers, outermost first, and of the env."""
    types = [type(env)]
    while isinstance(env, gymnasium.Wrapper):
        env = env.env
        types.append(type(env))
    return types


class _ShrinkPixels(Transform):
    """Replace the rendered ``"pixels"`` ([*batch, H, W, 3] uint8) by the stored ``"frame"``
    ([*batch, h, w, 3]) on every step and reset, all envs of a batch in one
    :func:`_shrink_frame` call: the collector then never holds a full-size frame (LunarLander
    renders 400×600×3 bytes per step). The frame of a state is the one it was rendered with,
    bit-identical to shrinking an episode's frames afterwards (each frame is averaged alone).

    Args:
        size: (height, width) of the stored frame.
    """

    def __init__(self, size: tuple[int, int]) -> None:
        super().__init__(in_keys=[_PIXELS], out_keys=[keys.FRAME])
        self.size = (int(size[0]), int(size[1]))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pixels = next_tensordict.pop(_PIXELS)
        batch = pixels.shape[:-3]
        frame = _shrink_frame(pixels.reshape(-1, *pixels.shape[-3:]), self.size)
        return next_tensordict.set(keys.FRAME, frame.reshape(*batch, *frame.shape[1:]))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        pixels = observation_spec[_PIXELS]
        del observation_spec[_PIXELS]
        shape = (*pixels.shape[:-3], *self.size, pixels.shape[-1])
        observation_spec[keys.FRAME] = Bounded(0, 255, shape=shape, dtype=torch.uint8, device=pixels.device)
        return observation_spec


def _framed(env: EnvBase, frame_size: tuple[int, int] | None) -> EnvBase:
    """``env`` storing small frames (:class:`_ShrinkPixels`), or itself without ``frame_size``.
    A new env around it (``auto_unwrap=False``): a caller's env keeps its own transforms."""
    return env if frame_size is None else TransformedEnv(env, _ShrinkPixels(frame_size), auto_unwrap=False)


def _framed_factory(factory: Callable[[], EnvBase], frame_size: tuple[int, int] | None) -> Callable[[], EnvBase]:
    """A picklable factory of :func:`_framed` envs, for the workers: frames cross from the
    worker processes already small."""
    return factory if frame_size is None else functools.partial(_make_framed, factory, frame_size)


def _make_framed(factory: Callable[[], EnvBase], frame_size: tuple[int, int]) -> EnvBase:
    return _framed(factory(), frame_size)


def _episodes(
    batches: Iterable[TensorDictBase], whole: bool, by_time: bool = False, idle: Collection[int] = ()
) -> Iterator[TensorDictBase]:
    """Complete episodes. ``whole``: each batch is one already; otherwise cut ``[streams, T]``
    batches at ``("next", "done")``, holding each stream's unfinished parts for its next batch
    (in-flight episodes are never yielded). Within a batch, stream by stream, or with
    ``by_time`` in the order they end (on the same step: by stream), as envs stepping
    together end them. The rows of the streams in ``idle`` (:class:`_Budgeted` envs that
    begin no more episodes) after their last episode are dropped after each batch.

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


#: rows of ended episodes labelled and stored in one call: a call per episode would pay the
#: teacher's and the storage's per-call cost for each of many short episodes
_LABEL_ROWS = 2048


def _numbered(episode: TensorDictBase, index: int) -> TensorDictBase:
    """``episode`` with its index and the step of each state in it."""
    episode[keys.EPISODE] = torch.full((len(episode),), index, dtype=torch.long)
    episode[keys.STEP] = episode["step_count"].reshape(-1)
    return episode


def _store(
    rows: _ScratchRows, waiting: list[TensorDictBase], teacher: Teacher, frame_size: tuple[int, int] | None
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
    if frame_size is not None:  # shrunk by the env (_ShrinkPixels)
        stored.append(keys.FRAME)
    return rows.select(*stored)


class _ScratchRows:
    """The rows kept so far, in a memory-mapped buffer sized from the request: room for
    ``episodes`` × the first stored episodes' mean length (+25 %) at first, then twice the capacity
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

    def extend(self, rows: TensorDictBase, episodes: int = 1) -> None:
        """Store ``rows``, which hold ``episodes`` whole episodes (for the first estimate)."""
        needed = len(self) + len(rows)
        if needed > self.capacity:
            first = math.ceil(1.25 * self.episodes * len(rows) / episodes)
            estimate = first if self.buffer is None else 2 * self.capacity
            self._grow(max(needed, estimate), rows)
        self.buffer.extend(rows)

    def _grow(self, capacity: int, layout: TensorDictBase) -> None:
        """Move the rows into a buffer of ``capacity`` rows shaped as ``layout``'s, once the disk
        is found to have room for it."""
        old, old_dir = self.buffer, self._dir()
        self._grown += 1
        ensure_room(self._dir(), capacity, layout)
        self.buffer, self.capacity = new_buffer(capacity, self._dir()), capacity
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
    rows = TeacherDataset(buffer, {"size": size})
    folder = path / "buffer" / "storage" if path is not None else None
    ensure_room(folder, size, rows.all_rows)
    final = new_buffer(size, folder)
    for _, chunk in rows.iter_chunks():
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
