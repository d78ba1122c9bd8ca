"""Teacher datasets: states the teacher visits, its latents and answers, in a TorchRL
replay buffer on disk (``LazyMemmapStorage``, ``SamplerWithoutReplacement`` for epochs).

Layout of a dataset folder::

    path/meta.json    what the dataset holds (sizes, keys, teacher returns)
    path/buffer/      TensorDictReplayBuffer.dumps() output

Each row holds ``latent`` (encoded once: the encoder is frozen), ``("teacher", "action")``
(the teacher's deterministic answer on that state, the distillation label),
``("teacher", "logits")`` for discrete teachers, ``action`` (what was executed, which
differs from the label under epsilon-greedy exploration), ``episode``, ``step``, the
observation keys, and optionally a small rendered ``frame`` (uint8, H×W×3).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import MemoryMappedTensor, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import EnvBase, ExplorationType
from torchrl.modules import EGreedyModule
from tqdm.auto import tqdm

from torchrl_protopool.modules.teacher import Teacher

__all__ = ["DatasetError", "RowReader", "TeacherDataset", "action_index", "collect_teacher_dataset"]

FORMAT = "torchrl_protopool.teacher_dataset/1"
LABEL_KEY = ("teacher", "action")
LOGITS_KEY = ("teacher", "logits")


class DatasetError(RuntimeError):
    """A teacher dataset folder is missing, empty, corrupt or holds invalid values."""


def _new_buffer(size: int, scratch_dir: Path | None, batch_size: int) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyMemmapStorage(size, scratch_dir=scratch_dir),
        sampler=SamplerWithoutReplacement(drop_last=False),
        batch_size=batch_size,
    )


def _file_of(tensor: torch.Tensor) -> str | None:
    try:
        return tensor.filename if isinstance(tensor, MemoryMappedTensor) else None
    except RuntimeError:  # a memory-mapped tensor in anonymous shared memory
        return None


def _remapped(td: TensorDictBase) -> TensorDictBase:
    """``td`` through fresh memory maps of its files (leaves without a file as they are)."""

    def fresh(tensor: torch.Tensor) -> torch.Tensor:
        name = _file_of(tensor)
        return MemoryMappedTensor.from_filename(name, tensor.dtype, tensor.shape) if name else tensor

    return td.apply(fresh)


#: pages the kernel maps around each page fault of a file map (Linux's fault_around_bytes)
_FAULT_AROUND = 64 * 1024


class RowReader:
    """Rows of a dataset by index (a tensor of indices or a slice), as in-memory copies.

    Pages read through a memory map count towards the process's RSS until the map is
    dropped, however large the dataset: the reader renews its maps once it may have made
    ``remap_bytes`` resident (a random row costs up to 64 KiB per entry, as the kernel
    maps the pages around each fault), so reading a dataset larger than RAM keeps RSS
    bounded; the OS page cache still keeps whatever fits.

    Args:
        dataset: the dataset to read.
        keys: the entries to read (default: all).
        remap_bytes: resident bytes allowed before the maps are renewed; ``0`` renews them
            on every read.

    Examples:
        >>> reader = dataset.reader(["latent", ("teacher", "action")])
        >>> batch = reader[torch.randint(len(dataset), (32,))]  # 32 rows, in memory
        >>> first = reader[0:1024]  # a slice is copied too
    """

    def __init__(
        self, dataset: TeacherDataset, keys: Sequence[NestedKey] | None = None, remap_bytes: int = 256 * 2**20
    ) -> None:
        source = dataset.buffer.storage._storage  # the whole storage: its leaves know their files
        self._source = source if keys is None else source.select(*keys)
        self._len = len(dataset)
        leaves = list(self._source.values(True, True))
        self._row_bytes = [t[0].numel() * t.element_size() for t in leaves]
        self._file_bytes = [t.numel() * t.element_size() for t in leaves]
        self.remap_bytes = remap_bytes
        self._view: TensorDictBase | None = None
        self._resident = 0

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index: torch.Tensor | slice) -> TensorDictBase:
        if self._view is None or self._resident >= self.remap_bytes:
            self._view, self._resident = None, 0  # drop the old maps first
            self._view = _remapped(self._source)[: self._len]
        if isinstance(index, slice):
            rows = self._view[index].clone()  # a slice is a view into the map
            cost = [rows.numel() * b for b in self._row_bytes]
        else:
            rows = self._view[torch.as_tensor(index)]  # advanced indexing copies
            cost = [rows.numel() * max(b, _FAULT_AROUND) for b in self._row_bytes]
        self._resident += sum(min(c, f) for c, f in zip(cost, self._file_bytes, strict=True))
        return rows


class TeacherDataset:
    """A teacher dataset on disk: the replay buffer and its metadata.

    Iterating over :attr:`buffer` gives one epoch of shuffled batches
    (``SamplerWithoutReplacement``); :meth:`iter_chunks` streams it in order and
    :meth:`rows` / :meth:`reader` read rows by index, both with bounded memory however
    large the dataset (see :class:`RowReader`).
    """

    def __init__(self, buffer: TensorDictReplayBuffer, meta: dict, path: Path | None = None) -> None:
        self.buffer, self.meta, self.path = buffer, meta, path

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def storage(self) -> TensorDictBase:
        """The stored rows as one TensorDict (memory-mapped while collecting)."""
        return self.buffer.storage[: len(self)]

    @property
    def latent_key(self):
        key = self.meta["latent_key"]
        return tuple(key) if isinstance(key, list) else key

    @property
    def discrete(self) -> bool:
        return self.meta["discrete"]

    def batches(self, batch_size: int) -> TensorDictReplayBuffer:
        """A buffer over the same storage whose iteration is one epoch of shuffled batches."""
        return TensorDictReplayBuffer(
            storage=self.buffer.storage,
            sampler=SamplerWithoutReplacement(drop_last=False),
            batch_size=batch_size,
        )

    def iter_chunks(
        self,
        chunk_size: int = 16384,
        keys: Sequence[NestedKey] | None = None,
        rows: tuple[int, int] | None = None,
    ) -> Iterator[tuple[int, TensorDictBase]]:
        """Yield ``(start, rows[start:start + chunk_size])`` (in-memory copies) in dataset
        order; with ``keys`` only those entries are read from disk (e.g. the latents, not
        Pong's frame stacks); ``rows=(lo, hi)`` restricts to that range (a distributed
        rank's shard). Memory stays bounded by about two chunks."""
        reader = self.reader(keys, remap_bytes=0)
        lo, hi = rows if rows is not None else (0, len(self))
        for start in range(lo, hi, chunk_size):
            yield start, reader[start : min(start + chunk_size, hi)]

    def reader(self, keys: Sequence[NestedKey] | None = None, remap_bytes: int = 256 * 2**20) -> RowReader:
        """A :class:`RowReader` of ``keys`` (for many random reads, e.g. training batches)."""
        return RowReader(self, keys, remap_bytes)

    def rows(self, index: torch.Tensor | Sequence[int], keys: Sequence[NestedKey] | None = None) -> TensorDictBase:
        """The rows at ``index`` (an in-memory copy; only ``keys`` if given)."""
        return self.reader(keys, remap_bytes=0)[torch.as_tensor(index)]

    def latents(self, index: torch.Tensor | Sequence[int]) -> torch.Tensor:
        """The encoder latents at ``index``, as float32 [len(index), latent_dim]."""
        return self.rows(index, [self.latent_key]).get(self.latent_key).float()

    def labels(self) -> torch.Tensor:
        """The teacher's actions: class indices [n] (discrete) or actions [n, N]."""
        chunks = self.iter_chunks(keys=[LABEL_KEY])
        out = [action_index(c.get(LABEL_KEY)) if self.discrete else c.get(LABEL_KEY) for _, c in chunks]
        return torch.cat(out)

    def grown(self, capacity: int, scratch_dir: str | Path | None = None) -> TeacherDataset:
        """A copy of this dataset in a buffer with room for ``capacity`` rows, for
        :meth:`append` (online distillation). Rows without a ``source`` get 0 (the teacher's
        own episodes)."""
        if capacity < len(self):
            raise ValueError(f"capacity {capacity} is smaller than the dataset ({len(self)} rows).")
        buffer = _new_buffer(capacity, Path(scratch_dir) if scratch_dir is not None else None, 32)
        for _, chunk in self.iter_chunks():
            chunk = chunk.to_tensordict()
            if "source" not in chunk.keys():
                chunk["source"] = torch.zeros(len(chunk), dtype=torch.long)
            buffer.extend(chunk)
        return TeacherDataset(buffer, {**self.meta, "capacity": capacity})

    def first_episodes(self, episodes: int) -> TeacherDataset:
        """A copy holding only episodes ``0 .. episodes - 1`` (in memory)."""
        if not 1 <= episodes <= self.meta["episodes"]:
            raise ValueError(f"episodes must be in [1, {self.meta['episodes']}], got {episodes}.")
        rows = self.storage[self.storage["episode"] < episodes].to_tensordict()
        buffer = _new_buffer(len(rows), None, 32)
        buffer.extend(rows)
        returns = self.meta["teacher_returns"][:episodes]
        meta = {**self.meta, "size": len(rows), "episodes": episodes, "teacher_returns": returns}
        return TeacherDataset(buffer, meta)

    def append(self, rows: TensorDictBase) -> None:
        """Append labelled rows (the same keys as the stored ones) to a :meth:`grown` dataset."""
        capacity = self.meta.get("capacity", self.meta["size"])
        if len(self) + len(rows) > capacity:
            raise DatasetError(
                f"appending {len(rows)} rows to a dataset of {len(self)} would exceed its capacity {capacity}: "
                "grow it first with TeacherDataset.grown(capacity)."
            )
        keys = [k for k in self.storage.keys(include_nested=True, leaves_only=True) if k != "index"]  # the buffer's own
        self.buffer.extend(rows.select(*keys))
        self.meta["size"] = len(self)

    def save(self, path: str | Path) -> None:
        """Write the buffer (``dumps``) and ``meta.json`` under ``path`` (a :meth:`grown`
        dataset writes its rows only, so that :meth:`load` reads it back)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        buffer = self.buffer
        if buffer.storage.max_size != len(self):
            buffer = _new_buffer(len(self), None, 32)
            for _, chunk in self.iter_chunks():
                buffer.extend(chunk)
        buffer.dumps(path / "buffer")
        meta = {k: v for k, v in self.meta.items() if k != "capacity"}
        (path / "meta.json").write_text(json.dumps({**meta, "size": len(self)}, indent=2))
        self.path = path

    @classmethod
    def load(cls, path: str | Path, batch_size: int = 32, check_finite: bool = True) -> TeacherDataset:
        """Load and validate a dataset written by :func:`collect_teacher_dataset`.

        The buffer's files are memory-mapped in place, not copied: loading costs no memory
        however large the dataset, and writing into the loaded storage writes the files
        (:meth:`grown` makes a writable copy). ``check_finite`` streams every row once.

        Raises:
            DatasetError: the folder is not a dataset, is empty or corrupt, or holds NaN/inf.
        """
        path = Path(path)
        meta_file = path / "meta.json"
        if not meta_file.is_file():
            raise DatasetError(
                f"{path} is not a teacher dataset (no meta.json): create one with "
                "`protopool collect` or torchrl_protopool.collect_teacher_dataset."
            )
        try:
            meta = json.loads(meta_file.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{meta_file} is corrupt ({err}): collect the dataset again.") from err
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{path} holds format {meta.get('format')!r}, expected {FORMAT!r}.")
        if meta.get("size", 0) < 1:
            raise DatasetError(f"{path} is an empty dataset: collect at least one teacher episode.")
        # scratch_dir = the saved storage: TorchRL maps its files in place instead of copying them
        buffer = _new_buffer(meta["size"], path / "buffer" / "storage", batch_size)
        try:
            buffer.loads(path / "buffer")
        except Exception as err:  # memmap/json/pickle errors of a damaged folder
            raise DatasetError(
                f"the replay buffer under {path / 'buffer'} is corrupt or incomplete "
                f"({type(err).__name__}: {err}): collect the dataset again."
            ) from err
        if len(buffer) != meta["size"]:
            raise DatasetError(
                f"{path} should hold {meta['size']} rows but its buffer has {len(buffer)}: "
                "it was truncated; collect the dataset again."
            )
        dataset = cls(buffer, meta, path)
        if check_finite:
            dataset.check_finite()
        return dataset

    def check_finite(self) -> None:
        """Raise :class:`DatasetError` naming the first row and key holding NaN or inf."""
        keys = [self.latent_key, LABEL_KEY] + ([LOGITS_KEY] if self.meta.get("has_logits") else [])
        for start, chunk in self.iter_chunks(keys=keys):
            for key in keys:
                value = chunk.get(key)
                if value.is_floating_point() and not torch.isfinite(value).all():
                    row = start + int((~torch.isfinite(value)).flatten(1).any(1).nonzero()[0])
                    raise DatasetError(
                        f"dataset {self.path or ''} holds NaN/inf in {key!r} at row {row}: check the teacher "
                        "and its encoder on that state, then collect again."
                    )


def action_index(action: torch.Tensor) -> torch.Tensor:
    """Discrete actions as class indices, whether one-hot [.., n] or categorical."""
    if action.ndim >= 2 and action.shape[-1] > 1:
        return action.argmax(-1)
    return action.reshape(action.shape[0]).long()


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
        >>> data.storage["latent"].shape[-1]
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
    buffer = _new_buffer(max_frames, scratch, 32)
    keys = [*teacher.in_keys, teacher.latent_key, LABEL_KEY, "action", "episode", "step", ("next", "reward")]
    keys += [LOGITS_KEY] if teacher.logits_key is not None else []
    keys += ["frame"] if frame_size is not None else []

    def store(episode: TensorDictBase) -> None:
        teacher.label(episode)
        if frame_size is not None:
            episode["frame"] = _shrink_frame(episode["pixels"], frame_size)
        buffer.extend(episode.select(*keys))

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
    final = _new_buffer(size, path / "buffer" / "storage" if path is not None else None, 32)
    for _, chunk in TeacherDataset(buffer, {"size": size}).iter_chunks():
        final.extend(chunk)
    latent_key = teacher.latent_key
    meta = {
        "format": FORMAT,
        "size": size,
        "episodes": len(returns),
        "teacher_returns": returns,
        "latent_key": list(latent_key) if isinstance(latent_key, tuple) else latent_key,
        "latent_dim": teacher.latent_dim,
        "discrete": teacher.discrete,
        "num_actions": teacher.num_actions,
        "has_logits": teacher.logits_key is not None,
        "exploration": exploration,
        "seed": seed,
    }
    return TeacherDataset(final, meta)
