"""Past one machine: collection over workers, data-parallel distillation, datasets larger than RAM.

    python benchmarks/scale.py --out benchmarks/results/scale
    python benchmarks/scale.py --parts memory --sizes 10000,100000,1000000

Three parts, each measured in fresh processes and saved in OUT/scale.json as soon as it is
done (tables in OUT/scale.md, plot OUT/scale.png) (a second run skips the parts already there; --force redoes them):

- ``collect``: teacher frames/s for 1 and 2 workers, in one process (``Collector``), in worker
  processes (``MultiSyncCollector``) and on a local Ray cluster (``RayCollector``, 127.0.0.1).
  Rate = (frames of a long run − frames of a short run) / (their time difference), which
  cancels the start-up cost (spawning workers, connecting to Ray).
- ``ddp``: distillation samples/s for 1 and 2 ``torchrun`` processes (gloo), same global batch.
- ``memory``: synthetic datasets of 1536-d latents (Pong's latent size) at each --sizes; in a
  fresh process per training mode: load (which checks every row for NaN), one epoch of
  Shared-PW-Net, one push of its prototypes onto their nearest states; their times and the
  process's peak RSS after each (stored as ``projection_s`` / ``rss_projection_mib``, the keys
  of earlier results). Modes: ``stream`` reads every batch from the memory maps (RSS bounded,
  datasets larger than RAM), ``in_memory`` loads the latents and labels once (the default
  whenever they fit in half the free memory), ``compiled`` is ``in_memory`` with
  ``Distiller(compile=True)`` (its compile time counted in the epoch). Nothing is held out
  (``val_fraction=0``): the epoch is the training epoch alone, without the held-out checks
  and the fidelity gate's reference. ``--force`` re-measures the sizes and modes given and
  keeps the other rows.

The synthetic datasets are written under --scratch (outside the repository) and deleted
after their measurement unless --keep.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

# Ray reads these when imported (torchrl may import it): the local cluster of the collect part
# is loopback only, without token authentication (see docs/scaling.md for a real cluster)
os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import torch

from torchrl_protopool import (
    DistillConfig,
    Distiller,
    SharedPWNet,
    TeacherDataset,
    collect_teacher_dataset,
    make_env,
    wrap_teacher,
)
from torchrl_protopool.data import new_buffer
from torchrl_protopool.distributed import init_from_env, world
from torchrl_protopool.teachers import build_ppo_actor, load_named_teacher
from torchrl_protopool.training import push_prototypes

LATENT_DIM = 1536
CHUNK = 16384


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def wide_teacher():
    """An untrained LunarLander teacher with a 1536-d latent (seeded: the same in every process)."""
    torch.manual_seed(0)
    env = make_env("LunarLander-v3")
    return wrap_teacher(build_ppo_actor(env, hidden=LATENT_DIM), env=env)


def write_synthetic(path: Path, size: int) -> None:
    """A ``size``-row dataset in the real format: the rows of one real episode of
    :func:`wide_teacher`, repeated, with Gaussian latents labelled by a fixed linear head."""
    teacher = wide_teacher()
    template = collect_teacher_dataset(make_env("LunarLander-v3"), teacher, 1, path.with_name(path.name + "-template"))
    rows = template.rows(torch.arange(CHUNK) % len(template)).exclude("index")
    head = torch.randn(LATENT_DIM, teacher.num_actions, generator=torch.Generator().manual_seed(1)) / LATENT_DIM**0.5
    # the buffer's storage lives where the dataset is saved: saving it then copies nothing
    buffer = new_buffer(size, path / "buffer" / "storage")
    gen = torch.Generator().manual_seed(0)
    for start in range(0, size, CHUNK):
        n = min(CHUNK, size - start)
        chunk = rows[:n].clone()
        latent = torch.randn(n, LATENT_DIM, generator=gen)
        logits = latent @ head
        chunk["latent"], chunk["teacher", "logits"] = latent, logits
        chunk["teacher", "action"] = torch.nn.functional.one_hot(logits.argmax(-1), teacher.num_actions)
        index = torch.arange(start, start + n)
        chunk["episode"], chunk["step"] = index // 1000, index % 1000
        buffer.extend(chunk)
    meta = {**template.meta, "size": size, "episodes": -(-size // 1000), "teacher_returns": [], "synthetic": True}
    TeacherDataset(buffer, meta).save(path)
    shutil.rmtree(template.path)


def measure_memory(path: Path, mode: str) -> dict:
    """Load, one epoch (batch 32, random init, ``mode`` ``stream``, ``in_memory`` or
    ``compiled``) and a push timed alone: times and peak RSS. ``epoch_s`` is the epoch's
    steps (the history's ``train_s``), ``setup_s`` the rest of the fit (loading the rows
    into memory, initialisation)."""
    torch.set_num_threads(1)
    teacher = wide_teacher()
    out = {"rss_start_mib": peak_rss_mib(), "mode": mode}
    t0 = time.perf_counter()
    dataset = TeacherDataset.load(path)
    out.update(states=len(dataset), load_s=time.perf_counter() - t0, rss_load_mib=peak_rss_mib())
    student = SharedPWNet(teacher, 2 * teacher.num_actions, 2)
    cfg = DistillConfig(epochs=1, freeze_last=0, init="random", val_fraction=0.0)
    t0 = time.perf_counter()
    in_memory, compiled = mode != "stream", mode == "compiled"
    distiller = Distiller(student, dataset, cfg, logger=None, progress=False, in_memory=in_memory, compile=compiled)
    history = distiller.fit(resume=False)
    out.update(fit_s=time.perf_counter() - t0, rss_fit_mib=peak_rss_mib())
    t0 = time.perf_counter()
    push_prototypes(student.head, dataset)
    # the keys keep the push's older name, so that committed results still plot
    out.update(projection_s=time.perf_counter() - t0, rss_projection_mib=peak_rss_mib())
    out["epoch_s"] = history[0]["train_s"]  # the epoch's steps (compiling included)
    out["setup_s"] = out["fit_s"] - out["epoch_s"] - out["projection_s"]  # rows into memory, initialisation
    out["disk_mib"] = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20
    return out


def measure_ddp(data: Path, teacher_name: str, epochs: int, batch_size: int) -> dict | None:
    """Run under torchrun: train ``epochs`` epochs; rank 0 returns samples/s."""
    torch.set_num_threads(1)
    init_from_env()
    teacher, _ = load_named_teacher(teacher_name)
    dataset = TeacherDataset.load(data)
    cfg = DistillConfig(epochs=epochs, freeze_last=0, init="random", batch_size=batch_size)
    distiller = Distiller(SharedPWNet(teacher, 2 * teacher.num_actions, 2), dataset, cfg, logger=None, progress=False)
    t0 = time.perf_counter()
    distiller.fit(resume=False)
    seconds = time.perf_counter() - t0
    if world()[0] != 0:
        return None
    return {"samples_per_s": epochs * len(dataset) / seconds, "seconds": seconds, "states": len(dataset)}


def child(args: list[str]) -> None:
    """Entry point of the measuring processes; prints one JSON line."""
    kind, *rest = args
    if kind == "write":
        write_synthetic(Path(rest[0]), int(rest[1]))
        result = {}
    elif kind == "memory":
        result = measure_memory(Path(rest[0]), rest[1])
    else:  # ddp
        result = measure_ddp(Path(rest[0]), rest[1], int(rest[2]), int(rest[3]))
    if result is not None:
        print("RESULT " + json.dumps(result), flush=True)


def run_child(args: list[str], launcher: list[str] | None = None) -> dict:
    cmd = [*(launcher or [sys.executable]), __file__, "--child", *args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    return json.loads(next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))[7:])


def part_memory(sizes: list[int], scratch: Path, keep: bool, modes: list[str]) -> list[dict]:
    rows = []
    for size in sizes:
        path = scratch / f"synthetic-{size}"
        if not (path / "meta.json").exists():
            shutil.rmtree(path, ignore_errors=True)
            t0 = time.perf_counter()
            run_child(["write", str(path), str(size)])
            print(f"wrote {size:,} states in {time.perf_counter() - t0:.0f} s", flush=True)
        for mode in modes:
            row = run_child(["memory", str(path), mode])
            rows.append(row)
            print(json.dumps(row), flush=True)
        if not keep:
            shutil.rmtree(path)
    return rows


def ray_cluster(env: dict) -> tuple[str, list[str]]:
    ray = str(Path(sys.executable).with_name("ray"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = [ray, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2"]
    subprocess.run([*start, "--include-dashboard", "false", "--disable-usage-stats"], env=env, check=True)
    return f"127.0.0.1:{port}", [ray, "stop", "--force"]


def part_collect(teacher_name: str, scratch: Path, episodes: tuple[int, int]) -> list[dict]:
    teacher, env_factory = load_named_teacher(teacher_name)
    rows = []
    address, stop = ray_cluster(dict(os.environ))
    try:
        # one process holds one env (Collector); 2 workers: MultiSyncCollector, or RayCollector
        for mode, workers in (("process", 1), ("multiprocess", 2), ("ray", 1), ("ray", 2)):
            runs = []
            for n in episodes:
                t0 = time.perf_counter()
                data = collect_teacher_dataset(
                    env_factory,
                    teacher,
                    n,
                    scratch / f"collect-{mode}-{workers}-{n}",
                    workers=workers,
                    ray_address=address if mode == "ray" else None,
                    progress=False,
                    overwrite=True,
                )
                runs.append((len(data), time.perf_counter() - t0))
            (f0, t0_), (f1, t1) = runs
            row = {"mode": mode, "workers": workers, "frames_per_s": (f1 - f0) / (t1 - t0_), "runs": runs}
            rows.append(row)
            print(json.dumps(row), flush=True)
    finally:
        subprocess.run(stop, capture_output=True)
        shutil.rmtree(scratch, ignore_errors=True)
    return rows


def part_ddp(teacher_name: str, data: Path, epochs: int, batch_sizes: list[int]) -> list[dict]:
    rows = []
    for batch_size in batch_sizes:
        for procs in (1, 2):
            launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs)]
            args = ["ddp", str(data), teacher_name, str(epochs), str(batch_size)]
            row = {"processes": procs, "batch_size": batch_size, **run_child(args, launcher)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    bars = {
        "collect": (0, "mode", "workers", "frames_per_s", "teacher frames / s", "collection"),
        "ddp": (1, "batch_size", "processes", "samples_per_s", "training samples / s", "distillation by global batch"),
    }
    for part, (i, group, count, value, ylabel, title) in bars.items():
        if part in results:
            rows = results[part]
            axes[i].bar([f"{r[group]}\n{r[count]} {count}" for r in rows], [r[value] for r in rows])
            axes[i].set_ylabel(ylabel)
            axes[i].set_title(title)
    if "memory" in results:
        rows = sorted(results["memory"], key=lambda r: r["states"])
        ax = axes[2]
        streamed = [r for r in rows if r.get("mode", "stream") == "stream"]
        n = [r["states"] for r in streamed]
        for key, label in (
            ("load_s", "load + NaN check"),
            ("epoch_s", "one epoch, streamed"),
            ("projection_s", "push"),
        ):
            ax.loglog(n, [r[key] for r in streamed], "o-", label=label)
        for mode, label in (("in_memory", "one epoch, in memory"), ("compiled", "one epoch, in memory, compiled")):
            in_ram = [r for r in rows if r.get("mode") == mode]
            if in_ram:
                ax.loglog([r["states"] for r in in_ram], [r["epoch_s"] for r in in_ram], "o-", label=label)
        rows = streamed
        ax.set_xlabel("states (1536-d latents)")
        ax.set_ylabel("seconds")
        ax.legend(loc="upper left")
        twin = ax.twinx()
        twin.semilogx(n, [r["rss_projection_mib"] / 1024 for r in rows], "k--s", label="peak RSS")
        twin.set_ylabel("peak RSS (GiB)")
        twin.set_ylim(0, max(2.0, 1.2 * max(r["rss_projection_mib"] for r in rows) / 1024))
        twin.legend(loc="lower right")
        ax.set_title("datasets larger than memory")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(results: dict) -> str:
    """The results as the tables of docs/scaling.md."""
    lines = []
    if "collect" in results:
        lines += ["| collection | workers | teacher frames/s |", "|---|---|---|"]
        lines += [f"| {r['mode']} | {r['workers']} | {r['frames_per_s']:,.0f} |" for r in results["collect"]]
        lines.append("")
    if "ddp" in results:
        lines += ["| distillation | global batch | samples/s |", "|---|---|---|"]
        rows = results["ddp"]
        lines += [f"| {r['processes']} process(es) | {r['batch_size']} | {r['samples_per_s']:,.0f} |" for r in rows]
        lines.append("")
    if "memory" in results:
        lines += [
            "| states | on disk | training reads | load + NaN check | one epoch | rows into memory, init | push "
            "| peak RSS (at start, imports only) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(results["memory"], key=lambda r: (r["states"], r.get("mode", "stream"))):
            lines.append(
                f"| {r['states']:,} | {r['disk_mib'] / 1024:.2f} GiB | {r.get('mode', 'stream')} | {r['load_s']:.1f} s "
                f"| {r['epoch_s']:.1f} s | {r['setup_s']:.1f} s "
                f"| {r['projection_s']:.1f} s | {r['rss_projection_mib'] / 1024:.2f} GiB "
                f"({r['rss_start_mib'] / 1024:.2f}) |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        return child(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results/scale")
    parser.add_argument("--parts", default="collect,ddp,memory")
    parser.add_argument("--teacher", default="demo", help="teacher for collect and ddp (default: the bundled one)")
    parser.add_argument("--episodes", default="2,12", help="short,long collection runs (episodes)")
    parser.add_argument("--ddp-data", default=None, help="dataset for ddp (default: 30 teacher episodes, collected)")
    parser.add_argument("--ddp-epochs", type=int, default=3)
    parser.add_argument("--ddp-batch", default="32,512", help="global batch sizes")
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument(
        "--modes",
        default="stream,in_memory",
        help="memory part: how training reads the rows (stream, in_memory, compiled)",
    )
    parser.add_argument("--scratch", default="/tmp/protopool-scale")
    parser.add_argument("--keep", action="store_true", help="keep the synthetic datasets")
    parser.add_argument(
        "--force",
        action="store_true",
        help="redo the parts already in OUT/scale.json (memory: only the --sizes and --modes given)",
    )
    args = parser.parse_args()
    out, scratch = Path(args.out), Path(args.scratch)
    out.mkdir(parents=True, exist_ok=True)
    result_file = out / "scale.json"
    results = json.loads(result_file.read_text()) if result_file.exists() else {}
    results["machine"] = {"cpus": os.cpu_count(), "torch": torch.__version__}
    for part in args.parts.split(","):
        if part in results and not args.force:
            print(f"{part}: already in {result_file}")
            continue
        t0 = time.perf_counter()
        if part == "collect":
            short, long = (int(v) for v in args.episodes.split(","))
            results[part] = part_collect(args.teacher, scratch / "collect", (short, long))
        elif part == "ddp":
            data = Path(args.ddp_data) if args.ddp_data else scratch / "ddp-data"
            if not (data / "meta.json").exists():
                teacher, env_factory = load_named_teacher(args.teacher)
                collect_teacher_dataset(env_factory(), teacher, 30, data, progress=False)
            results[part] = part_ddp(args.teacher, data, args.ddp_epochs, [int(b) for b in args.ddp_batch.split(",")])
        elif part == "memory":
            sizes = [int(s) for s in args.sizes.split(",")]
            rows = part_memory(sizes, scratch, args.keep, args.modes.split(","))
            measured = {(r["states"], r["mode"]) for r in rows}
            kept = [r for r in results.get(part, []) if (r["states"], r.get("mode", "stream")) not in measured]
            results[part] = kept + rows
        else:
            raise SystemExit(f"unknown part {part!r}: choose among collect, ddp, memory")
        results.setdefault("seconds", {})[part] = time.perf_counter() - t0
        result_file.write_text(json.dumps(results, indent=2))
    plot(results, out / "scale.png")
    (out / "scale.md").write_text(markdown(results))
    print(markdown(results))
    print(f"wrote {result_file}, {out / 'scale.md'} and {out / 'scale.png'}")


if __name__ == "__main__":
    main()
