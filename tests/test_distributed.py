"""Data-parallel distillation: 2 torchrun processes on loopback (gloo) agree with each other
and with one process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch

from torchrl_protopool import Distiller, SharedPWNet, TeacherDataset

sys.path.insert(0, str(Path(__file__).parent))
from ddp_distill import config


def test_two_ranks_hold_identical_prototypes_matching_one_process(dataset, teacher, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += [str(Path(__file__).parent / "ddp_distill.py"), str(dataset.path), str(tmp_path)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    rank0, rank1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), name  # every rank holds the same model
    assert (tmp_path / "student.pt").exists() and (tmp_path / "checkpoint.pt").exists()  # rank 0 wrote them
    single = SharedPWNet(teacher, 6, 2)
    Distiller(single, TeacherDataset.load(dataset.path), config(), logger=None, progress=False).fit(resume=False)
    # the tolerance: the same projected states and the same greedy actions. Parameters are not
    # compared one by one: where the true gradient is zero (φ's last bias cancels in the
    # distances), Adam turns float-rounding differences of the all-reduce into ±lr steps
    latents = dataset.all_rows.select("latent").to_tensordict()
    ours_idx, theirs_idx = rank0["prototype_index"], single.head.prototype_index
    # the all-reduce's rounding can tip a push between two consecutive, near-identical states
    z = latents["latent"].as_subclass(torch.Tensor)
    gap = (z[ours_idx] - z[theirs_idx]).norm(dim=-1) / z.std(0).norm()
    assert (ours_idx == theirs_idx).float().mean() >= 0.8 and (gap < 0.05).all(), (ours_idx, theirs_idx, gap)
    ranked = SharedPWNet(teacher, 6, 2)
    ranked.head.load_state_dict(rank0)
    ours = ranked.eval().act_from_latent(latents.clone())["logits"].argmax(-1)
    theirs = single.eval().act_from_latent(latents.clone())["logits"].argmax(-1)
    assert (ours == theirs).float().mean() >= 0.99
