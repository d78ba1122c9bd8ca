"""Pong: the original preprocessing as TorchRL transforms, the DuelCNN loader, a tiny run."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

cv2 = pytest.importorskip("cv2")
pytest.importorskip("ale_py")

from torchrl_protopool import (  # noqa: E402
    CheckpointError,
    DistillConfig,
    Distiller,
    SharedPWNet,
    collect_teacher_dataset,
    explain_decisions,
)
from torchrl_protopool.explain.figures import plot_gallery, prototype_images  # noqa: E402
from torchrl_protopool.teachers import default_weights, load_named_teacher  # noqa: E402
from torchrl_protopool.teachers.pong import DuelCNN, PongFrame, load_pong_dqn, make_pong  # noqa: E402

WEIGHTS = default_weights("pong-dqn")  # under $PROTOPOOL_TEACHERS_DIR (tests/conftest.py: ../shared/teachers)
needs_weights = pytest.mark.skipif(
    WEIGHTS is None or not WEIGHTS.is_file(), reason="pong_dqn/pong-cnn-900.pkl is not under $PROTOPOOL_TEACHERS_DIR"
)


def test_frame_transform_is_the_reference_arithmetic():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 210, 160, 3), dtype=np.uint8)
    out = PongFrame()._apply_transform(torch.from_numpy(rgb))
    assert out.shape == (2, 64, 80) and out.dtype == torch.float32
    for i in range(2):
        gray = cv2.cvtColor(rgb[i], cv2.COLOR_BGR2GRAY)  # BGR on an RGB frame, as the original
        # the swap is real: R weighs 0.114, B 0.299
        weighted = rgb[i] @ np.array([0.114, 0.587, 0.299])
        assert np.abs(gray.astype(float) - weighted).max() <= 1.0
        expected = cv2.resize(gray[20:210], (64, 80), interpolation=cv2.INTER_LINEAR).reshape(64, 80) / 255.0
        np.testing.assert_array_equal(out[i].numpy(), expected.astype(np.float32))
    # a reshape, not a transpose: the first output row is the first 80 pixels of the 80x64 image
    small = cv2.resize(cv2.cvtColor(rgb[0], cv2.COLOR_BGR2GRAY)[20:210], (64, 80))
    np.testing.assert_array_equal(out[0, 0].numpy(), (small.reshape(-1)[:80] / 255.0).astype(np.float32))


def test_env_stacks_four_frames_newest_first():
    env = make_pong()
    assert env.action_spec.space.n == 6
    td = env.reset(seed=0)
    obs = td["observation"]
    assert obs.shape == (4, 64, 80) and 0.0 <= obs.min() and obs.max() <= 1.0
    assert all(torch.equal(obs[0], obs[k]) for k in range(1, 4))  # reset: the first frame repeated
    previous = obs
    for _ in range(3):
        td = env.step(td.set("action", env.action_spec.rand()))["next"]
        frame = PongFrame()._apply_transform(td["pixels"])
        assert torch.equal(td["observation"][0], frame)  # newest first
        assert torch.equal(td["observation"][1:], previous[:3])
        previous = td["observation"]
    env.close()


def test_per_frame_batchnorm_equals_train_mode_at_batch_size_one():
    torch.manual_seed(0)
    net = DuelCNN(per_frame_bn=True)
    for bn in (net.bn1, net.bn2, net.bn3):
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.2, 0.2)
    obs = torch.rand(3, 4, 64, 80)
    original = copy.deepcopy(net)
    original.per_frame_bn = False
    original.train()  # the original's mode: BatchNorm on one frame's statistics
    expected = torch.cat([original.features(obs[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(net.features(obs), expected, rtol=1e-4, atol=1e-5)
    assert net.features(obs).shape == (3, 1536)


def test_loader_rejects_a_wrong_state_dict(tmp_path):
    state = DuelCNN().state_dict()
    state.pop("Vlinear2.bias")
    state["conv1.weight"] = torch.zeros(16, 4, 8, 8)
    torch.save(state, tmp_path / "bad.pkl")
    with pytest.raises(CheckpointError, match=r"missing \['Vlinear2.bias'\].*conv1.weight: file \(16, 4, 8, 8\)"):
        load_pong_dqn(tmp_path / "bad.pkl")


@needs_weights
def test_tiny_end_to_end_on_the_real_teacher(tmp_path):
    teacher, env_factory = load_named_teacher("pong-dqn")
    assert teacher.latent_dim == 1536 and teacher.num_actions == 6 and teacher.discrete
    dataset = collect_teacher_dataset(
        env_factory(), teacher, 1, tmp_path / "data", epsilon=0.0495, frame_size=(42, 32), progress=False
    )
    assert len(dataset) > 500 and dataset.all_rows["frame"].shape[1:] == (42, 32, 3)
    cfg = DistillConfig(epochs=3, freeze_last=1, batch_size=64)
    student = SharedPWNet(teacher, 6, 2)
    history = Distiller(student, dataset, cfg, logger=None, progress=False).fit()
    assert history[-1]["loss_distill"] < history[0]["loss_distill"]
    td = student(env_factory().reset())
    assert td["action"].shape == (6,) and td["action"].sum() == 1
    rollout = make_pong().rollout(200, student.eval())  # a real collector-style run of the student
    assert rollout["observation"].shape == (200, 4, 64, 80) and rollout["action"].sum() == 200
    expl = explain_decisions(student, rollout[:20], dataset)
    assert expl["prototypes", "stack"].shape == (6, 4, 64, 80)  # the stacked frames of each real state
    assert plot_gallery(expl, tmp_path / "gallery") == 6
    assert prototype_images(expl)[0].shape == (64, 320, 3)
