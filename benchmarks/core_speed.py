"""Speed of the core pieces, as ratios measured in one process on one machine.

1. Distillation seconds per epoch on the demo's dataset (Shared-PW-Net M=8, K=2), against a
   minimal plain-PyTorch loop of the same model and loss written below (tensors in RAM, the
   same batch size, Adam): the physical limit of this machine for that arithmetic.
2. Forward time of the student vs the teacher, batches of 1 and 256 (ratio student/teacher),
   with the plain-tensor floor of the same arithmetic, and on the paper's Pong DQN when its
   weights are found (``PROTOPOOL_TEACHERS_DIR``).
3. Dataset collection frames/s (TorchRL Collector + labelling + memmap buffer) vs a plain
   gymnasium loop running the same teacher network (ratio).

    python benchmarks/core_speed.py --data runs/demo/data --out benchmarks/results/core
    python benchmarks/gpu_speed.py     # the same ratios on CUDA, in under 5 minutes

Writes ``OUT/core_speed.json`` and ``OUT/core_speed.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import matplotlib
import torch
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_protopool import (
    DistillConfig,
    Distiller,
    SharedPWNet,
    Teacher,
    TeacherDataset,
    collect_teacher_dataset,
    make_env,
    wrap_teacher,
)
from torchrl_protopool.evaluation import mean_se
from torchrl_protopool.objectives import DEFAULT_CLUSTER_COEFFS
from torchrl_protopool.teachers import load_demo_teacher, load_named_teacher

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def sync(device: torch.device) -> None:
    """Wait for the GPU's queued work, so that a timing covers it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn, repeats: int, device: torch.device | None = None) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls (after a warm-up call)."""
    device = device or torch.device("cpu")
    fn()
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def forward_ratio(student, teacher, obs, batch: int, repeats: int, device: torch.device, plain: bool = True) -> dict:
    """Median forward time of student and teacher on the first ``batch`` rows of ``obs`` on
    ``device``, as policies (tensordict in, action out: the collector's path); with ``plain``,
    the same arithmetic as plain tensor calls too (``plain_ratio``: the floor for an MLP
    teacher whose head is one linear layer, where the student's prototype head has a
    projection MLP and the distances)."""
    obs = obs[:batch].to(device)
    if batch == 1:
        obs = obs[0]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        t_student = time_call(lambda: student(obs.clone()), repeats, device)
        t_teacher = time_call(lambda: teacher.actor(obs.clone()), repeats, device)
        row = {"batch": batch, "student_s": t_student, "teacher_s": t_teacher, "ratio": t_student / t_teacher}
        if plain:
            x = obs["observation"]
            teacher_net, encoder_net = teacher.actor.module[0].module, student.encoder.module
            row["plain_student_s"] = time_call(lambda: student.head(encoder_net(x))[0].argmax(-1), repeats, device)
            row["plain_teacher_s"] = time_call(lambda: teacher_net(x).argmax(-1), repeats, device)
            row["plain_ratio"] = row["plain_student_s"] / row["plain_teacher_s"]
    return row


def pong_forward(repeats: int, device: torch.device) -> list[dict] | None:
    """The forward ratios on the paper's Pong DQN (a CNN encoder: most of the arithmetic is
    the teacher's own), Shared-PW-Net P12-S3 as in Table 1; ``None`` without its weights."""
    try:
        teacher, env_factory = load_named_teacher("pong-dqn")
    except (FileNotFoundError, ImportError):
        return None
    teacher.to(device)
    student = SharedPWNet(teacher, 12, 3).eval().to(device)
    obs = env_factory().rollout(256).select(*teacher.in_keys)  # random play: 256 real frames
    sizes = ((1, repeats), (256, max(5, repeats // 30)))  # 256 frames take ~0.15 s on a CPU core
    return [forward_ratio(student, teacher, obs, b, n, device, plain=False) for b, n in sizes]


def plain_gym_fps(net: torch.nn.Module, steps: int, seed: int) -> float:
    """Frames/s of a bare gymnasium loop: obs → teacher logits → argmax → step."""
    env = gym.make("LunarLander-v3")
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            action = int(net(torch.as_tensor(obs)).argmax())
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


#: the loss's coefficients for the demo's discrete student, as the library's loss takes them
CLUSTER, SEPARATION = DEFAULT_CLUSTER_COEFFS["discrete"]


def plain_loss(head: torch.nn.Module, latent: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """The bare loop's loss: ``head(latent)`` and the five loss terms written out."""
    out, sim, _, _, assign = head(latent)
    assign = assign[0]
    present = assign.sum(-1).clamp(max=1.0)[label]
    unit = torch.nn.functional.normalize(assign, dim=1)
    cos = torch.einsum("nmk,nml->nkl", unit, unit)
    return (
        torch.nn.functional.cross_entropy(out, label)
        + (cos.sum() - cos.diagonal(dim1=1, dim2=2).sum()) / 8
        - CLUSTER * (sim * present).max(-1).values.mean()
        + SEPARATION * (sim * (1 - present)).max(-1).values.mean()
        + 1e-5 * (head.weight * (1.0 - head.own_slots)).abs().sum()
    )


def plain_step(
    head: torch.nn.Module, latent: torch.Tensor, label: torch.Tensor, opt: torch.optim.Optimizer, loss=plain_loss
) -> None:
    """One step of the bare loop: :func:`plain_loss` (or a compiled one), backward, Adam."""
    value = loss(head, latent, label)
    opt.zero_grad()
    value.backward()
    opt.step()


def plain_epoch_times(
    teacher: Teacher, dataset: TeacherDataset, epochs: int, batch: int, device: torch.device
) -> tuple[float, float | None]:
    """Epoch times of the same head and loss terms in a bare loop (:func:`plain_step`): the
    latents and labels as tensors on ``device``, ``randperm`` batches, fused Adam as the
    library's."""
    torch.manual_seed(0)
    head = SharedPWNet(teacher, 8, 2).head.train().to(device)
    latents = dataset.latents(torch.arange(len(dataset))).to(device)
    labels = dataset.labels().to(device)
    opt = torch.optim.Adam(head.parameters(), lr=0.01, weight_decay=1e-8, fused=True)
    times = []
    for _ in range(epochs):
        sync(device)
        t0 = time.perf_counter()
        for idx in torch.randperm(len(dataset), device=device).split(batch):
            plain_step(head, latents[idx], labels[idx], opt)
        sync(device)
        times.append(time.perf_counter() - t0)
    return mean_se(times)


def epoch_times(distiller: Distiller, epochs: int) -> tuple[float, float | None]:
    """Mean ± SE of the wall time of each of ``epochs`` epochs, timed one by one."""
    times = []
    for e in range(1, epochs + 1):
        sync(distiller.device)
        t0 = time.perf_counter()
        distiller.fit(until_epoch=e)
        sync(distiller.device)
        times.append(time.perf_counter() - t0)
    return mean_se(times)


def measure(args: argparse.Namespace, teacher: Teacher, dataset: TeacherDataset) -> dict:
    """The three measurements, in this process (results as written to ``core_speed.json``)."""
    device = torch.device(args.device)
    # 1. distillation epochs (each timed separately; no push, no logging). Nothing held out:
    # the same rows as the plain loop, and no fidelity gate, whose reference MLP (about 2 s
    # here, once per run) had been timed as part of the last epoch
    student = SharedPWNet(teacher, 8, 2)
    cfg = DistillConfig(epochs=args.epochs, freeze_last=0, batch_size=32, val_fraction=0)
    ours = Distiller(student, dataset, cfg, logger=None, progress=False, device=device)
    epoch_mean, epoch_se = epoch_times(ours, args.epochs)
    plain_mean, plain_se = plain_epoch_times(teacher, dataset, args.epochs, 32, device)

    # 1b. several seeds in one vmapped run (how the table harness trains its 15 seeds)
    stacked = Distiller(
        SharedPWNet(teacher, 8, 2), dataset, cfg, seeds=range(args.members), logger=None, progress=False, device=device
    )
    stacked_mean, stacked_se = epoch_times(stacked, args.epochs)

    # 2. forward passes, student and teacher on the device
    student.eval().to(device)
    teacher.actor.to(device)  # the student's encoder is the teacher's
    obs = dataset.all_rows[:256].select("observation").to_tensordict()
    forward = [forward_ratio(student, teacher, obs, b, args.repeats, device) for b in (1, 256)]
    student.to("cpu")
    teacher.actor.to("cpu")

    # 3. collection vs a plain gymnasium loop, same teacher network
    t0 = time.perf_counter()
    collected = collect_teacher_dataset(
        make_env("LunarLander-v3"), teacher, args.collect_episodes, seed=7, progress=False
    )
    collect_fps = len(collected) / (time.perf_counter() - t0)
    gym_fps = plain_gym_fps(teacher.actor.module[0].module, len(collected), seed=7)

    return {
        "dataset_states": len(dataset),
        "distill_epoch_s": {"mean": epoch_mean, "se": epoch_se, "epochs": args.epochs, "batch_size": 32},
        "plain_loop_epoch_s": {"mean": plain_mean, "se": plain_se, "ratio": epoch_mean / plain_mean},
        "stacked_epoch_s": {
            "members": args.members,
            "mean": stacked_mean,
            "se": stacked_se,
            "speedup": args.members * epoch_mean / stacked_mean,
        },
        "forward": forward,
        "forward_pong": pong_forward(args.repeats, device),
        "collection": {
            "states": len(collected),
            "collector_fps": collect_fps,
            "plain_gym_fps": gym_fps,
            "ratio": collect_fps / gym_fps,
        },
        "torch_threads": torch.get_num_threads(),
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
    }


def plot(results: dict, path: Path) -> None:
    """The ratios as bars, against 1 (equal speed)."""
    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    labels = [
        "ours/plain loop\nepoch time",
        "student/teacher\nforward, batch 1",
        "student/teacher\nforward, batch 256",
        "collector/plain gym\nframes/s",
        f"{results['stacked_epoch_s']['members']} seeds vmapped\nvs one by one",
    ]
    forward, speedup = results["forward"], results["stacked_epoch_s"]["speedup"]
    values = [results["plain_loop_epoch_s"]["ratio"], forward[0]["ratio"], forward[1]["ratio"]]
    values += [results["collection"]["ratio"], speedup]
    ax.bar(labels, values, color=["tab:purple", "tab:blue", "tab:blue", "tab:orange", "tab:green"])
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    for i, v in enumerate(values):
        ax.text(i, v, f"{v:.2f}", ha="center", va="bottom")
    ax.set_ylabel("ratio (same process)")
    epoch_s = results["distill_epoch_s"]["mean"]
    ax.set_title(f"distillation: {epoch_s:.2f} s/epoch on {results['dataset_states']} states")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="runs/demo/data", help="the demo's dataset (collected if missing)")
    parser.add_argument("--out", default="benchmarks/results/core")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--collect-episodes", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--members", type=int, default=15, help="seeds trained together in one vmapped run")
    parser.add_argument("--device", default="cpu", help="where students and teacher run (envs stay on the CPU)")
    parser.add_argument("--dataset-episodes", type=int, default=30, help="episodes of the dataset when collected")
    parser.add_argument("--stem", default="core_speed", help="OUT/STEM.json and OUT/STEM.png")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env("LunarLander-v3")
    teacher = wrap_teacher(load_demo_teacher(env), env=env)
    if (Path(args.data) / "meta.json").exists():
        dataset = TeacherDataset.load(args.data)
    else:
        dataset = collect_teacher_dataset(env, teacher, args.dataset_episodes, args.data, progress=False)
    results = measure(args, teacher, dataset)
    (out / f"{args.stem}.json").write_text(json.dumps(results, indent=2))
    plot(results, out / f"{args.stem}.png")
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
