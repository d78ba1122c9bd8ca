"""Teacher datasets: real env + Collector + LazyMemmapStorage on disk."""

from __future__ import annotations

import functools
import gc
import json
import os
import re
import shutil

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import DatasetError, TeacherDataset, collect_teacher_dataset, make_env
from torchrl_protopool.data.collect import _shrink_frame
from torchrl_protopool.data.teacher_dataset import FORMAT, new_buffer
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
    loaded = TeacherDataset.load(dataset.path, batch_size=7)
    assert len(loaded) == len(dataset)
    for key in ("latent", ("teacher", "action"), "episode", "step"):
        assert torch.equal(loaded.all_rows[key], dataset.all_rows[key])
    seen = torch.cat([b["index"] for b in loaded.batches(7)])
    assert sorted(seen.tolist()) == list(range(len(loaded)))  # one epoch = every row once


def test_epsilon_greedy_keeps_greedy_labels(teacher, tmp_path):
    data = collect_teacher_dataset(
        make_env("LunarLander-v3"), teacher, 1, tmp_path / "eps", exploration=0.5, seed=3, progress=False
    )
    rows = data.all_rows
    executed, label = rows["action"].argmax(-1), rows["teacher", "action"].argmax(-1)
    assert (executed != label).float().mean() > 0.1  # exploration happened
    assert torch.equal(label, rows["teacher", "logits"].argmax(-1))  # labels stay greedy


def test_frames_are_stored_small(tmp_path):
    torch.manual_seed(0)
    env = make_env("LunarLander-v3", from_pixels=True)
    from torchrl_protopool import wrap_teacher

    crasher = wrap_teacher(build_ppo_actor(env), env=env)  # untrained: crashes within a few hundred steps
    data = collect_teacher_dataset(env, crasher, 1, tmp_path / "frames", frame_size=(20, 30), progress=False)
    frames = data.all_rows["frame"]
    assert frames.shape == (len(data), 20, 30, 3) and frames.dtype == torch.uint8
    assert frames.float().std() > 0
    pixels = torch.arange(4 * 6 * 3, dtype=torch.uint8).reshape(1, 4, 6, 3)
    assert torch.equal(_shrink_frame(pixels, (2, 3))[0, 0, 0], pixels[0, :2, :2].float().mean((0, 1)).round().byte())


def test_existing_dataset_is_not_overwritten_silently(dataset, teacher):
    with pytest.raises(DatasetError, match="overwrite=True"):
        collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, dataset.path, progress=False)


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
    copy.buffer.storage._storage["latent"][5, 3] = float("nan")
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
    buffer = new_buffer(rows, tmp_path / "scratch", 32)
    for start in range(0, rows, 1024):
        buffer.extend(TensorDict({"latent": torch.arange(start, start + 1024.0)[:, None].expand(1024, dim)}, [1024]))
    (tmp_path / "big").mkdir()
    buffer.dumps(tmp_path / "big" / "buffer")
    (tmp_path / "big" / "meta.json").write_text(json.dumps({"format": FORMAT, "size": rows, "latent_key": "latent"}))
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
