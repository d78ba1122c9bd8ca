"""Distiller: it learns, resumes exactly, and explains bad input."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_protopool import (
    CheckpointError,
    DistillConfig,
    Distiller,
    NonFiniteLossError,
    PrototypeDistillationLoss,
    PushSchedule,
    SharedPWNet,
    TeacherDataset,
)
from torchrl_protopool.evaluation import dataset_fidelity
from torchrl_protopool.seeding import derive
from torchrl_protopool.training import compile as compile_module
from torchrl_protopool.training.compile import cpp_compiler


def _config(epochs=8, batch_size=64, **kw):
    return DistillConfig(epochs=epochs, freeze_last=2, batch_size=batch_size, push=PushSchedule(start=3), **kw)


def test_short_distillation_learns(dataset, teacher, tmp_path, device):
    """On every device at hand: the heads train there and come back to the encoder's device."""
    student = SharedPWNet(teacher, 8, 2)
    distiller = Distiller(student, dataset, _config(12, batch_size=16), out_dir=tmp_path, progress=False, device=device)
    assert distiller.device == device and student.head.prototypes.device == device
    history = distiller.fit()
    assert student.head.prototypes.device.type == "cpu"  # where the teacher's encoder is
    first, last = history[0]["loss_distill"], history[-1]["loss_distill"]
    assert last < 0.5 * first
    assert [h["epoch"] for h in history if h["pushed"]] == [3, 5, 7, 9]  # 9: the last epoch before the frozen phase
    # kept model: prototypes are real training states, its assignment is hard, it agrees with the teacher
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    assert torch.equal(student.head.prototypes.detach(), latents[student.head.prototype_index])
    assert not student.training
    accuracy = dataset_fidelity(student, teacher, dataset)["dataset_accuracy"]
    assert accuracy > 0.8, accuracy  # the majority action is 41% of these states
    assert (tmp_path / "student.pt").exists() and (tmp_path / "history.json").exists()
    assert any((tmp_path / "logs").rglob("*.csv"))
    reloaded = SharedPWNet.load(tmp_path / "student.pt", teacher)
    obs = dataset.all_rows[:16].select("observation").to_tensordict()
    assert torch.equal(reloaded(obs.clone())["logits"], student(obs.clone())["logits"])


def test_resume_matches_uninterrupted_run(dataset, teacher, tmp_path):
    whole = SharedPWNet(teacher, 6, 2)
    Distiller(whole, dataset, _config(6), out_dir=tmp_path / "a", logger=None, progress=False).fit()
    part = SharedPWNet(teacher, 6, 2)
    Distiller(part, dataset, _config(6), out_dir=tmp_path / "b", logger=None, progress=False).fit(until_epoch=4)
    resumed = SharedPWNet(teacher, 6, 2)  # a new process would start from fresh objects
    history = Distiller(resumed, dataset, _config(6), out_dir=tmp_path / "b", logger=None, progress=False).fit()
    assert len(history) == 6
    for (name, a), b in zip(whole.head.state_dict().items(), resumed.head.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_several_seeds_train_at_once_and_resume(dataset, teacher, tmp_path):
    """Four students in one vmapped run: each learns from its own initialisation, gets its
    own prototypes (real states), is saved, and an interrupted run resumes exactly."""
    seeds = [3, 4, 5, 6]

    def four(out):
        return Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(6), seeds=seeds, out_dir=out, progress=False)

    whole = four(tmp_path / "a")
    history = whole.fit()
    assert len(whole.students) == 4 and len(history[0]["member_loss"]) == 4
    assert all(last < first for first, last in zip(history[0]["member_loss"], history[-1]["member_loss"], strict=True))
    latents = dataset.all_rows["latent"].as_subclass(torch.Tensor)
    for student, seed in zip(whole.students, seeds, strict=True):
        assert torch.equal(student.head.prototypes.detach(), latents[student.head.prototype_index])
        assert dataset_fidelity(student, teacher, dataset)["dataset_accuracy"] > 0.6
        reloaded = SharedPWNet.load(tmp_path / "a" / f"student_seed{seed}.pt", teacher)
        assert torch.equal(reloaded.head.prototypes, student.head.prototypes.detach())
    heads = [s.head.assignment_logits.detach() for s in whole.students]
    assert not torch.allclose(heads[0], heads[1])  # independent members
    four(tmp_path / "b").fit(until_epoch=4)
    resumed = four(tmp_path / "b")  # a new process would start from fresh objects
    resumed.fit()
    for a, b in zip(whole.students, resumed.students, strict=True):
        for (name, x), y in zip(a.head.state_dict().items(), b.head.state_dict().values(), strict=True):
            assert torch.equal(x, y), name
    other_seeds = Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(6), seeds=[3, 4], out_dir=tmp_path / "b")
    with pytest.raises(CheckpointError, match="seeds"):
        other_seeds.fit()


def test_bad_checkpoint_and_mismatches(dataset, teacher, continuous_teacher, tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    distiller = Distiller(SharedPWNet(teacher, 4, 2), dataset, _config(2), out_dir=tmp_path, logger=None)
    with pytest.raises(CheckpointError, match="corrupt"):
        distiller.fit()
    with pytest.raises(ValueError, match="latents have size 64"):
        Distiller(SharedPWNet(continuous_teacher, 4, 2).__class__(_shrunk(continuous_teacher), 4, 2), dataset)
    with pytest.raises(CheckpointError, match="not found"):
        SharedPWNet.load(tmp_path / "missing.pt", teacher)


def _shrunk(teacher):
    """A continuous teacher with a different latent size (the encoder is not re-run)."""
    from dataclasses import replace

    return replace(teacher, latent_dim=teacher.latent_dim + 1)


def test_nan_latents_stop_training_clearly(dataset, teacher, tmp_path):
    bad = TeacherDataset.load(dataset.path).grown(len(dataset))  # a copy: a loaded dataset maps its files
    bad.all_rows["latent"][:] = float("nan")
    distiller = Distiller(SharedPWNet(teacher, 4, 2), bad, _config(2, init="random"), logger=None, progress=False)
    with pytest.raises(NonFiniteLossError, match="non-finite"):
        distiller.fit()


@pytest.mark.skipif(cpp_compiler() is None, reason="torch.compile on the CPU needs a C++ compiler")
def test_compiled_step_is_deterministic_resumes_exactly_and_learns_as_eager(dataset, teacher, tmp_path):
    """compile=True: the same weights twice, a resumed run equal to an uninterrupted one
    (the last, shorter batch and the frozen phase each compile their own graph), the
    losses of the eager run up to rounding; several seeds are refused."""

    def run(folder, compile, until_epoch=None):
        student = SharedPWNet(teacher, 6, 2)
        distiller = Distiller(
            student, dataset, _config(6), out_dir=folder, logger=None, progress=False, compile=compile
        )
        return student, distiller.fit(until_epoch=until_epoch)

    whole, history = run(tmp_path / "a", True)
    run(tmp_path / "b", True, until_epoch=3)
    resumed, _ = run(tmp_path / "b", True)
    for (name, a), b in zip(whole.head.state_dict().items(), resumed.head.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    _, eager = run(None, False)
    assert history[-1]["loss_distill"] < 0.5 * history[0]["loss_distill"]
    for mine, theirs in zip(history, eager, strict=True):
        assert mine["loss"] == pytest.approx(theirs["loss"], rel=0.05, abs=0.01)
    assert history[0]["loss"] == pytest.approx(eager[0]["loss"], rel=1e-4)
    with pytest.raises(ValueError, match="one Distiller per seed"):
        Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(2), seeds=[0, 1], logger=None, compile=True)


def test_compile_without_a_cpp_compiler_is_refused_with_the_fix(dataset, teacher, monkeypatch):
    monkeypatch.setattr(compile_module.shutil, "which", lambda name: None)
    with pytest.raises(ValueError, match=r"needs a C\+\+ compiler"):
        Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(2), logger=None, device="cpu", compile=True)


@pytest.mark.skipif(cpp_compiler() is None, reason="torch.compile on the CPU needs a C++ compiler")
def test_compiled_kernels_are_cached_outside_the_temporary_folder(tmp_path, monkeypatch):
    """Without $TORCHINDUCTOR_CACHE_DIR the kernels go to the user's cache folder (a later run
    finds them there); a folder the user set is kept."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", "unset below; restored after the test")
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    step = compile_module.compiled_step(lambda x: torch.sin(x) * 2)
    assert torch.allclose(step(torch.ones(3)), torch.sin(torch.ones(3)) * 2)
    cache = tmp_path / "torchrl_protopool" / "inductor"
    assert compile_module.inductor_cache_dir() == cache
    assert any(p.is_file() for p in cache.rglob("*")), "nothing compiled was cached"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    compile_module.compiled_step(lambda x: x)
    assert compile_module.inductor_cache_dir() == tmp_path / "mine"


def test_in_memory_and_streamed_batches_train_the_same_student(dataset, teacher):
    """Loading the entries into RAM once or reading each batch from the memory maps gives
    the same rows for the same indices, hence the same run."""
    from torchrl_protopool.data import InMemoryRows, RowReader

    keys = ["latent", ("teacher", "action")]
    index = torch.randperm(len(dataset))[:40]
    in_ram, streamed = dataset.batch_rows(keys, in_memory=True), dataset.batch_rows(keys, in_memory=False)
    assert isinstance(in_ram, InMemoryRows) and isinstance(streamed, RowReader)
    for a, b in zip(in_ram.tensors(index), streamed.tensors(index), strict=True):
        assert torch.equal(a, b)
    runs = []
    for in_memory in (True, False):
        student = SharedPWNet(teacher, 6, 2)
        cfg = _config(4)
        Distiller(student, dataset, cfg, logger=None, progress=False, device="cpu", in_memory=in_memory).fit()
        runs.append(student.head.state_dict())
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])


def test_resume_refuses_other_settings_or_another_dataset(dataset, teacher, tmp_path):
    Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(3), out_dir=tmp_path, progress=False).fit()
    with pytest.raises(CheckpointError, match=r"distill\.lr: 0\.01 → 0\.5.*only epochs, gate may change"):
        Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(4, lr=0.5), out_dir=tmp_path, progress=False).fit()
    fewer = dataset.first_episodes(2)
    with pytest.raises(CheckpointError, match="dataset"):
        Distiller(SharedPWNet(teacher, 6, 2), fewer, _config(4), out_dir=tmp_path, progress=False).fit()
    other_loss = PrototypeDistillationLoss(student := SharedPWNet(teacher, 6, 2), cluster_coeff=0.5)
    with pytest.raises(CheckpointError, match="loss"):  # e.g. the loss's defaults changed since the run began
        Distiller(student, dataset, _config(4), loss_module=other_loss, out_dir=tmp_path, progress=False).fit()
    longer = Distiller(SharedPWNet(teacher, 6, 2), dataset, _config(4), out_dir=tmp_path, progress=False)
    assert len(longer.fit()) == 4  # more epochs continue the same run
    restarted = Distiller(SharedPWNet(teacher, 6, 2), fewer, _config(2), out_dir=tmp_path, progress=False)
    assert len(restarted.fit(resume=False)) == 2


def test_held_out_episodes_choose_the_kept_epoch(dataset, teacher, tmp_path):
    from torchrl_protopool.data import episode_split

    train, val, episodes = episode_split(dataset, 0.34, seed=5)
    again = episode_split(dataset, 0.34, seed=5)
    assert torch.equal(train, again[0]) and episodes == again[2] and len(episodes) == 2
    rows_episode = dataset.all_rows["episode"].as_subclass(torch.Tensor)
    assert set(rows_episode[val].tolist()) == set(episodes)  # whole episodes
    assert not set(rows_episode[train].tolist()) & set(episodes)
    assert len(episode_split(dataset, 0.0, seed=5)[1]) == 0
    student = SharedPWNet(teacher, 8, 2)
    cfg = _config(8, val_fraction=0.34, seed=5)
    distiller = Distiller(student, dataset, cfg, out_dir=tmp_path, progress=False)
    history = distiller.fit()
    train, _, episodes = episode_split(dataset, 0.34, seed=derive(5, "split"))  # the run's own split
    assert torch.equal(distiller.train_rows, train) and distiller.val_episodes == episodes
    window = [h for h in history if distiller.keepable(h["epoch"])]
    best = max(window, key=lambda h: h["val_accuracy"])
    assert distiller.validation_fidelity(student)["val_accuracy"] == best["val_accuracy"]
    assert all(0.0 <= h["val_accuracy"] <= 1.0 for h in history)
    allowed = torch.zeros(len(dataset), dtype=torch.bool)
    allowed[train] = True
    assert allowed[student.head.prototype_index].all()  # prototypes are training states only
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert saved["state"]["validation_episodes"] == episodes and saved["config"]["distill"]["val_fraction"] == 0.34


def test_fidelity_gate_warns_on_a_too_small_student_only(tmp_path, teacher):
    """One prototype for four actions cannot be faithful; eight with two slots are."""
    import warnings

    from torchrl_protopool import collect_teacher_dataset, make_env
    from torchrl_protopool.training import LowFidelityWarning

    data = collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 6, tmp_path / "d", seed=2, progress=False)
    cfg = DistillConfig(epochs=10, freeze_last=2, batch_size=32, push=PushSchedule(start=3), val_fraction=0.34)
    with pytest.warns(LowFidelityWarning, match="more prototypes or slots"):
        tiny = Distiller(SharedPWNet(teacher, 1, 1), data, cfg, out_dir=tmp_path / "tiny", progress=False)
        tiny.fit()
    assert not tiny.fidelity[0]["passed"] and tiny.fidelity[0]["reference"] > tiny.fidelity[0]["student"] + 0.05
    assert json.loads((tmp_path / "tiny" / "fidelity.json").read_text())[0]["passed"] is False
    with warnings.catch_warnings():
        warnings.simplefilter("error", LowFidelityWarning)
        good = Distiller(SharedPWNet(teacher, 8, 2), data, cfg, logger=None, progress=False)
        good.fit()
    assert good.fidelity[0]["passed"], good.fidelity
