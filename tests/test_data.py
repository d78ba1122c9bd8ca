"""Teacher datasets: real env + Collector + LazyMemmapStorage on disk."""

from __future__ import annotations

import functools
import gc
import json
import os
import re
import shutil

import gymnasium
import pytest
import torch
from gymnasium.envs.box2d.lunar_lander import LunarLander
from tensordict import TensorDict
from torchrl.envs import ExplorationType, GymWrapper, SerialEnv, set_exploration_type

from torchrl_protopool import DatasetError, TeacherDataset, collect_teacher_dataset, make_env, wrap_teacher
from torchrl_protopool.data import scratch_rows
from torchrl_protopool.data.collectors import whole_episodes
from torchrl_protopool.data.frames import framed, shrink_frame
from torchrl_protopool.data.scratch_rows import ScratchRows
from torchrl_protopool.data.teacher_dataset import new_buffer
from torchrl_protopool.data.vector_envs import EpisodeBudget, batched_env
from torchrl_protopool.envs import with_counters
from torchrl_protopool.teachers import build_ppo_actor


def test_dataset_rows_are_the_teachers(dataset, teacher):
    rows = dataset.all_rows
    assert len(dataset) == dataset.meta["size"] > 0 and dataset.meta["episodes"] == 3
    # episodes 0..2, each step index running 0, 1, 2, ... within its episode
    assert rows["episode"].unique().tolist() == [0, 1, 2]
    for e in range(3):
        steps = rows["step"][rows["episode"] == e]
        assert torch.equal(steps, torch.arange(len(steps)))
    # the latent is the frozen encoder's, the label the teacher's deterministic action
    obs = rows.select("observation").to_tensordict()
    torch.testing.assert_close(teacher.encoder(obs.clone())["latent"], rows["latent"].as_subclass(torch.Tensor))
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        acted = teacher.actor(obs.clone())
    assert torch.equal(acted["action"], rows["teacher", "action"].as_subclass(torch.Tensor))
    assert torch.equal(rows["teacher", "logits"].argmax(-1), rows["teacher", "action"].argmax(-1))
    assert len(dataset.meta["teacher_returns"]) == 3


def test_save_load_round_trip(dataset):
    loaded = TeacherDataset.load(dataset.path)
    assert len(loaded) == len(dataset)
    for key in ("latent", ("teacher", "action"), "episode", "step", "index"):
        assert torch.equal(loaded.all_rows[key], dataset.all_rows[key])


def test_epsilon_greedy_keeps_greedy_labels(teacher, tmp_path):
    data = collect_teacher_dataset(
        make_env("LunarLander-v3"), teacher, 1, tmp_path / "eps", epsilon=0.5, seed=3, progress=False
    )
    rows = data.all_rows
    executed, label = rows["action"].argmax(-1), rows["teacher", "action"].argmax(-1)
    assert (executed != label).float().mean() > 0.1  # exploration happened
    assert torch.equal(label, rows["teacher", "logits"].argmax(-1))  # labels stay greedy
    meta = TeacherDataset.load(tmp_path / "eps").meta
    assert (meta["exploration_type"], meta["epsilon"], meta["exploration"]) == ("deterministic", 0.5, 0.5)
    assert data.explored


def _collect(teacher, episodes=1, **kwargs):
    return collect_teacher_dataset(make_env("LunarLander-v3"), teacher, episodes, progress=False, **kwargs)


def _same_rows(a, b) -> bool:
    keys = list(a.all_rows.keys(True, True))
    return len(a) == len(b) and all(torch.equal(a.all_rows[k], b.all_rows[k]) for k in keys)


def test_exploration_type_and_epsilon_say_how_the_teacher_acts(teacher, dataset):
    meta = dataset.meta
    assert (meta["exploration_type"], meta["epsilon"], meta["exploration"]) == ("deterministic", 0.0, "deterministic")
    assert not dataset.explored
    # with epsilon the collector runs RANDOM for the EGreedyModule: the teacher itself still takes its mode
    greedy = _collect(teacher, seed=2, epsilon=1e-9).all_rows
    assert torch.equal(greedy["action"], greedy["teacher", "action"].as_subclass(torch.Tensor))
    sampled = _collect(teacher, seed=2, exploration_type=ExplorationType.RANDOM, epsilon=1e-9)
    assert not torch.equal(sampled.all_rows["action"], sampled.all_rows["teacher", "action"])
    assert (sampled.meta["exploration_type"], sampled.meta["exploration"]) == ("random", 1e-9)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        _collect(teacher, epsilon=1.5)
    with pytest.raises(ValueError, match="DETERMINISTIC or RANDOM"):
        _collect(teacher, exploration_type="sample")


def test_epsilon_needs_a_discrete_teacher(continuous_teacher):
    with pytest.raises(ValueError, match="discrete teacher"):
        collect_teacher_dataset(make_env("LunarLanderContinuous-v3"), continuous_teacher, 1, epsilon=0.1)


def test_sampling_without_epsilon_is_recorded_in_the_exploration_field_too(teacher):
    sampled = _collect(teacher, seed=4, exploration_type=ExplorationType.RANDOM)
    meta = sampled.meta
    assert (meta["exploration_type"], meta["epsilon"], meta["exploration"]) == ("random", 0.0, "sample")
    assert sampled.explored


def test_a_seed_gives_the_same_dataset_and_leaves_the_callers_rng_alone(teacher):
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    first = _collect(teacher, seed=7, exploration_type=ExplorationType.RANDOM, epsilon=0.2)
    assert torch.equal(torch.rand(3), expected)  # the caller's stream goes on as if nothing ran
    again = _collect(teacher, seed=7, exploration_type=ExplorationType.RANDOM, epsilon=0.2)
    assert _same_rows(first, again) and first.meta["teacher_returns"] == again.meta["teacher_returns"]


def test_frames_are_stored_small(tmp_path):
    torch.manual_seed(0)
    env = make_env("LunarLander-v3", from_pixels=True)
    crasher = wrap_teacher(build_ppo_actor(env), env=env)  # untrained: crashes within a few hundred steps
    data = collect_teacher_dataset(env, crasher, 1, tmp_path / "frames", frame_size=(20, 30), progress=False)
    frames = data.all_rows["frame"]
    assert frames.shape == (len(data), 20, 30, 3) and frames.dtype == torch.uint8
    assert frames.float().std() > 0
    pixels = torch.arange(4 * 6 * 3, dtype=torch.uint8).reshape(1, 4, 6, 3)
    assert torch.equal(shrink_frame(pixels, (2, 3))[0, 0, 0], pixels[0, :2, :2].float().mean((0, 1)).round().byte())


@pytest.mark.parametrize(
    ("shape", "size"),
    [
        ((2, 400, 600, 3), (80, 120)),
        ((1, 96, 96, 3), (48, 48)),
        ((1, 300, 2, 1), (2, 1)),
        ((2, 210, 160, 3), (84, 84)),
        ((11, 40, 60, 3), (8, 12)),
    ],
)
def test_frames_shrink_to_the_area_means_interpolate_gives(shape, size):
    """Blocks summed where the size divides the frame (odd and even blocks, one taller than
    int16 could sum, a batch shrunk in chunks), F.interpolate elsewhere: the same bytes as
    F.interpolate(mode="area")."""
    pixels = torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    area = torch.nn.functional.interpolate(pixels.permute(0, 3, 1, 2).float(), size=size, mode="area")
    assert torch.equal(shrink_frame(pixels, size), area.round().byte().permute(0, 2, 3, 1))


def test_batched_envs_play_only_the_episodes_they_keep(teacher, monkeypatch):
    """num_envs > 1 begins exactly the episodes asked and keeps every one: the game steps once
    per stored state and renders once per stored frame, besides its resets (LunarLander's
    reset steps and renders once), none for an episode that would be dropped: an env with no
    episode left to begin idles."""
    calls = {"step": 0, "reset": 0, "render": 0}

    def counted(name):
        real = getattr(LunarLander, name)

        def call(self, *args, **kwargs):
            calls[name] += 1
            return real(self, *args, **kwargs)

        return call

    for name in calls:
        monkeypatch.setattr(LunarLander, name, counted(name))
    data = collect_teacher_dataset(_FACTORY, teacher, 5, seed=2, num_envs=4, progress=False)
    # resets: each env's seeding and the collector's first (2 × 4), the fifth episode's (1)
    assert data.meta["episodes"] == 5 and calls["reset"] == 9 and calls["step"] == len(data) + 9
    calls.update(step=0, reset=0, render=0)
    factory = functools.partial(make_env, "LunarLander-v3", from_pixels=True)
    with_frames = collect_teacher_dataset(factory, teacher, 3, seed=2, num_envs=2, frame_size=(20, 30), progress=False)
    # with frames the envs reset once more each when they are built, and render on every step
    assert calls["step"] == len(with_frames) + calls["reset"] and calls["render"] == calls["step"]


def test_existing_dataset_is_not_overwritten_silently(dataset, teacher):
    with pytest.raises(DatasetError, match="overwrite=True"):
        collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, dataset.path, progress=False)


def test_scratch_grows_with_the_rows_not_max_frames(teacher, tmp_path, monkeypatch):
    sizes = []

    def spy(size, scratch_dir=None):
        sizes.append(size)
        return new_buffer(size, scratch_dir)

    monkeypatch.setattr(scratch_rows, "new_buffer", spy)  # the scratch buffers and the final one
    (tmp_path / "d" / ".scratch").mkdir(parents=True)
    (tmp_path / "d" / ".scratch" / "left-over").write_bytes(b"0" * 1024)  # an interrupted run's
    data = collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 2, tmp_path / "d", progress=False)
    assert sizes[-1] == len(data) and max(sizes) < 4 * len(data)  # the scratch one(s), then the final one
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["buffer", "meta.json"]
    with pytest.raises(RuntimeError, match="only 0 of 1 teacher episodes ended within max_frames=50"):
        _collect(teacher, path=tmp_path / "e", max_frames=50, frames_per_batch=25)
    assert not (tmp_path / "e" / ".scratch").exists()


def test_scratch_rows_double_when_full(tmp_path):
    rows = ScratchRows(tmp_path / "scratch", episodes=2)
    for start in range(0, 70, 10):  # a first "episode" of 10 rows: room for 25, then 50, then 100
        rows.extend(TensorDict({"x": torch.arange(start, start + 10.0)}, [10]))
    assert rows.capacity == 100 and len(rows) == 70
    assert torch.equal(rows.buffer.storage[:70]["x"], torch.arange(70.0))
    assert [p.name for p in (tmp_path / "scratch").iterdir()] == ["rows-3"]  # the smaller ones are deleted
    stored_together = ScratchRows(None, episodes=8)
    stored_together.extend(TensorDict({"x": torch.arange(40.0)}, [40]), episodes=4)  # 10 rows per episode
    assert stored_together.capacity == 100  # 8 episodes of 10 rows, +25 %


def test_bad_folders_are_explained(dataset, tmp_path):
    with pytest.raises(DatasetError, match=r"no meta\.json"):
        TeacherDataset.load(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(dataset.path, broken)
    shutil.rmtree(broken / "buffer" / "storage")
    with pytest.raises(DatasetError, match="corrupt or incomplete"):
        TeacherDataset.load(broken)
    empty = tmp_path / "empty"
    shutil.copytree(dataset.path, empty)
    meta = json.loads((empty / "meta.json").read_text())
    (empty / "meta.json").write_text(json.dumps({**meta, "size": 0}))
    with pytest.raises(DatasetError, match="empty"):
        TeacherDataset.load(empty)
    (empty / "meta.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt"):
        TeacherDataset.load(empty)


def test_nan_in_dataset_is_found(dataset, tmp_path):
    copy = TeacherDataset.load(dataset.path).grown(len(dataset))  # a copy: a loaded dataset maps its files
    copy.all_rows["latent"][5, 3] = float("nan")  # a view of the copy's storage
    copy.save(tmp_path / "nan")
    with pytest.raises(DatasetError, match=r"NaN/inf in 'latent' at row 5"):
        TeacherDataset.load(tmp_path / "nan")


def test_worker_processes_collect_whole_episodes(teacher, tmp_path):
    """Two env workers (MultiSyncCollector): complete episodes numbered in the order they
    end, steps running from 0 in each, returns matching the stored rewards, teacher labels."""
    data = collect_teacher_dataset(
        functools.partial(make_env, "LunarLander-v3"), teacher, 4, tmp_path / "w", workers=2, progress=False
    )
    rows = data.all_rows
    assert rows["episode"].unique().tolist() == [0, 1, 2, 3] and data.meta["episodes"] == 4
    for e in range(4):
        mine = rows[rows["episode"] == e]
        assert torch.equal(mine["step"], torch.arange(len(mine)))
        assert mine["next", "reward"].sum().item() == pytest.approx(data.meta["teacher_returns"][e], rel=1e-4)
    obs = rows.select("observation").to_tensordict()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        assert torch.equal(teacher.actor(obs.clone())["action"], rows["teacher", "action"].as_subclass(torch.Tensor))
    assert TeacherDataset.load(tmp_path / "w").meta["size"] == len(data)
    with pytest.raises(ValueError, match="factory"):
        collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, workers=2)


def _mapped_mib(root) -> float:
    """Resident pages of this process's memory maps of files under ``root``, in MiB."""
    total, inside = 0, False
    with open("/proc/self/smaps") as smaps:
        for line in smaps:
            if re.match(r"[0-9a-f]+-[0-9a-f]+ ", line):  # a mapping's header: its file is the 6th field
                fields = line.split(maxsplit=5)
                inside = len(fields) == 6 and fields[5].startswith(str(root))
            elif inside and line.startswith("Rss:"):
                total += int(line.split()[1])
    return total / 1024


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="reads Linux /proc/self/smaps")
def test_reading_a_dataset_keeps_mapped_memory_bounded(tmp_path):
    rows, dim = 8192, 2048  # 64 MiB of latents on disk
    buffer = new_buffer(rows, tmp_path / "big" / "buffer" / "storage")  # written in place, as collection does
    for start in range(0, rows, 1024):
        buffer.extend(TensorDict({"latent": torch.arange(start, start + 1024.0)[:, None].expand(1024, dim)}, [1024]))
    TeacherDataset(buffer, {"size": rows, "latent_key": "latent"}).save(tmp_path / "big")  # hashed in place
    del buffer
    gc.collect()
    loaded = TeacherDataset.load(tmp_path / "big", check_finite=False)
    big = tmp_path / "big"
    assert _mapped_mib(big) < 1
    # every row streamed once, then read again at random through a reader renewing its maps every 4 MiB
    firsts = torch.cat([chunk["latent"][:, 0] for _, chunk in loaded.iter_chunks(512, keys=["latent"])])
    assert torch.equal(firsts, torch.arange(float(rows)))
    reader = loaded.reader(["latent"], remap_bytes=4 * 2**20)
    for index in torch.randperm(rows).split(32):
        batch = reader[index]["latent"]
        assert torch.equal(batch[:, -1], index.float())
    assert _mapped_mib(big) < 16
    assert torch.equal(loaded.rows([3, 1])["latent"][:, 0], torch.tensor([3.0, 1.0]))
    # the control: the same pages read through one map all stay resident
    assert float(loaded.all_rows["latent"].sum()) > 0 and _mapped_mib(big) > 48


_FACTORY = functools.partial(make_env, "LunarLander-v3")


def test_batched_envs_keep_whole_episodes_deterministically(teacher):
    """num_envs=4: the same dataset twice for a seed (and whatever the batch size), complete
    episodes numbered 0.., steps from 0 in each, returns matching the stored rewards, labels
    the teacher's deterministic answer, and gymnasium's in-process vector env under it."""
    first = collect_teacher_dataset(_FACTORY, teacher, 6, seed=5, num_envs=4, progress=False)
    again = collect_teacher_dataset(_FACTORY, teacher, 6, seed=5, num_envs=4, frames_per_batch=37, progress=False)
    assert _same_rows(first, again) and first.meta == again.meta
    rows = first.all_rows
    assert rows["episode"].unique().tolist() == list(range(6)) and first.meta["episodes"] == 6
    for e in range(6):
        mine = rows[rows["episode"] == e]
        assert torch.equal(mine["step"], torch.arange(len(mine)))
        assert mine["next", "reward"].sum().item() == pytest.approx(first.meta["teacher_returns"][e], rel=1e-4)
    obs = rows.select("observation").to_tensordict()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        assert torch.equal(teacher.actor(obs.clone())["action"], rows["teacher", "action"].as_subclass(torch.Tensor))
    assert len(set(first.meta["teacher_returns"])) == 6  # the envs play different episodes
    batched = batched_env(_FACTORY, _FACTORY(), 3, EpisodeBudget(3))
    assert isinstance(batched.base_env._env, gymnasium.vector.SyncVectorEnv) and batched.batch_size == (3,)
    batched.close()


def test_batched_envs_explore_deterministically(teacher):
    kwargs = {"seed": 3, "num_envs": 3, "exploration_type": ExplorationType.RANDOM, "epsilon": 0.3}
    first, again = (collect_teacher_dataset(_FACTORY, teacher, 3, progress=False, **kwargs) for _ in range(2))
    assert _same_rows(first, again)
    assert not torch.equal(first.all_rows["action"], first.all_rows["teacher", "action"])


class _Unrecorded(gymnasium.Wrapper):
    """A gym wrapper that ``gymnasium.make(env.spec)`` would not rebuild."""


def _unrecorded_env():
    return with_counters(GymWrapper(_Unrecorded(gymnasium.make("LunarLander-v3"))))


def test_envs_gymnasium_cannot_rebuild_step_in_a_serial_env(teacher):
    batched = batched_env(_unrecorded_env, _unrecorded_env(), 2, EpisodeBudget(2))
    assert isinstance(batched, SerialEnv)  # not started yet: nothing to close
    threads = torch.get_num_threads()
    data = collect_teacher_dataset(_unrecorded_env, teacher, 2, seed=1, num_envs=2, progress=False)
    assert torch.get_num_threads() == threads  # closing a SerialEnv resets it: restored
    rows = data.all_rows
    assert rows["episode"].unique().tolist() == [0, 1]
    for e in range(2):
        assert torch.equal(rows["step"][rows["episode"] == e], torch.arange(int((rows["episode"] == e).sum())))


def test_batched_episodes_come_in_the_order_they_end():
    """Three envs, batches of 4 steps: ends at (env, step) (1, 1), (0, 2), (2, 2) in the first
    batch, an episode of env 0 running on into the second, where (0, 1) and (1, 1) end (the
    tie: env 0 first)."""
    done = torch.zeros(3, 8, dtype=torch.bool)
    done[1, 1] = done[0, 2] = done[2, 2] = done[0, 5] = done[1, 5] = True
    steps = torch.arange(24).reshape(3, 8)
    batches = [
        TensorDict({"t": steps[:, s : s + 4], ("next", "done"): done[:, s : s + 4, None]}, [3, 4]) for s in (0, 4)
    ]
    ends = [episode["t"].tolist() for episode in whole_episodes(batches, whole=False, by_time=True)]
    assert ends == [[8, 9], [0, 1, 2], [16, 17, 18], [3, 4, 5], [10, 11, 12, 13]]
    # the workers' order (stream by stream within a batch) is kept for their old datasets
    streams = [episode["t"].tolist() for episode in whole_episodes(batches, whole=False)]
    assert streams == [[0, 1, 2], [8, 9], [16, 17, 18], [3, 4, 5], [10, 11, 12, 13]]


def test_frames_are_shrunk_on_every_step_as_stored_before():
    """ShrinkPixels keeps the frame of each state, shrunk as an episode's frames were
    afterwards, and drops the full one; a batched collection stores frames too."""
    plain = make_env("LunarLander-v3", from_pixels=True)
    shrunk = framed(make_env("LunarLander-v3", from_pixels=True), (20, 30))
    assert "pixels" not in shrunk.observation_spec.keys() and shrunk.observation_spec["frame"].shape == (20, 30, 3)
    plain.set_seed(4)
    shrunk.set_seed(4)
    torch.manual_seed(0)
    full = plain.rollout(5)
    torch.manual_seed(0)
    small = shrunk.rollout(5)
    assert "pixels" not in small.keys(True) and torch.equal(small["frame"], shrink_frame(full["pixels"], (20, 30)))
    assert torch.equal(small["next", "frame"], shrink_frame(full["next", "pixels"], (20, 30)))
    factory = functools.partial(make_env, "LunarLander-v3", from_pixels=True)
    torch.manual_seed(0)
    crasher = wrap_teacher(build_ppo_actor(plain), env=plain)
    data = collect_teacher_dataset(factory, crasher, 2, frame_size=(20, 30), num_envs=2, progress=False)
    assert data.all_rows["frame"].shape == (len(data), 20, 30, 3) and data.all_rows["frame"].float().std() > 0
    with pytest.raises(ValueError, match="renders 'pixels'"):
        collect_teacher_dataset(make_env("LunarLander-v3"), crasher, 1, frame_size=(20, 30))


def test_num_envs_requests_are_checked(teacher):
    with pytest.raises(ValueError, match="factory"):
        collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 2, num_envs=2)
    with pytest.raises(ValueError, match="num_envs must be"):
        collect_teacher_dataset(_FACTORY, teacher, 2, num_envs=0)
    with pytest.raises(ValueError, match="not both"):
        collect_teacher_dataset(_FACTORY, teacher, 2, num_envs=2, workers=2)
    # more envs than episodes: only as many as the episodes are made (here one: the one-env path)
    assert _same_rows(
        collect_teacher_dataset(_FACTORY, teacher, 1, seed=2, num_envs=8, progress=False), _collect(teacher, seed=2)
    )


def test_overwrite_builds_the_new_dataset_aside(teacher, tmp_path, monkeypatch):
    """A collection that dies while saving its replacement leaves the old dataset loadable."""
    from torchrl_protopool.data import collect as collect_module

    path = tmp_path / "d"
    old = collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, path, seed=0, progress=False)
    old_latents = old.all_rows["latent"].as_subclass(torch.Tensor).clone()

    def dies(self, where):
        raise KeyboardInterrupt  # as a kill during the write of the new rows

    monkeypatch.setattr(collect_module.TeacherDataset, "save", dies)
    with pytest.raises(KeyboardInterrupt):
        collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 2, path, seed=1, overwrite=True, progress=False)
    monkeypatch.undo()
    kept = TeacherDataset.load(path)
    assert torch.equal(kept.all_rows["latent"].as_subclass(torch.Tensor), old_latents)
    new = collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 2, path, seed=1, overwrite=True, progress=False)
    assert new.meta["episodes"] == 2 and TeacherDataset.load(path).meta["episodes"] == 2


def test_a_users_env_without_the_counters_is_collected(teacher, tmp_path):
    """An env the library did not build (no RewardSum, no StepCounter), alone or as a factory
    of batched envs: the counters collection reads are added, not assumed."""
    import functools

    from torchrl.envs import GymEnv

    alone = collect_teacher_dataset(GymEnv("LunarLander-v3"), teacher, 1, tmp_path / "alone", seed=2, progress=False)
    factory = functools.partial(GymEnv, "LunarLander-v3")
    batched = collect_teacher_dataset(factory, teacher, 2, tmp_path / "batched", seed=2, num_envs=2, progress=False)
    for data in (alone, batched):
        assert len(data) > 0 and len(data.meta["teacher_returns"]) == data.meta["episodes"]
        assert data.all_rows["step"].min() == 0


def test_the_dataset_records_how_often_the_labels_were_clipped(continuous_teacher, tmp_path):
    """A continuous actor whose actions leave the box: collected labels are clipped (the
    action the env executes), the dataset says how often, and a warning says so."""
    from torch import nn
    from torchrl.modules import Actor

    from torchrl_protopool import wrap_teacher

    env = make_env("LunarLanderContinuous-v3")
    net = nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 2))
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.copy_(torch.tensor([3.0, -0.5]))  # the main engine always beyond its bound
    with pytest.warns(UserWarning, match="clipped into the box"):
        leaving = wrap_teacher(Actor(net, spec=env.action_spec), env=env)
    with pytest.warns(UserWarning, match=r"on 50\.0% of the action entries"):
        data = collect_teacher_dataset(env, leaving, 1, tmp_path / "clipped", seed=0, progress=False)
    assert data.meta["clipped_labels"] == pytest.approx(0.5)
    assert data.labels()[:, 0].max() == 1.0
    inside = collect_teacher_dataset(make_env("LunarLanderContinuous-v3"), continuous_teacher, 1, tmp_path / "in",
                                     seed=0, progress=False)  # fmt: skip
    assert inside.meta["clipped_labels"] == 0.0
