"""Train a teacher with TorchRL's PPO (``ClipPPOLoss`` + GAE + ``Collector``).

Two architectures: ``arch="mlp"`` (vector observations), whose actor is a TensorDictModule
around an ``nn.Sequential`` MLP that :func:`~torchrl_protopool.wrap_teacher` splits
automatically (the latent is the last hidden layer); ``arch="carracing_cnn"``, the paper's
CarRacing black box (:mod:`~torchrl_protopool.teachers.carracing`), whose encoder is
:func:`~torchrl_protopool.teachers.carracing.carracing_encoder`.

Checkpoints are written every few batches to ``out_dir/checkpoint.pt`` (atomic rename);
running again with the same ``out_dir`` resumes from there.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torch.distributions import Categorical as CategoricalDist
from torch.optim.lr_scheduler import LambdaLR
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Categorical, OneHot
from torchrl.envs import EnvBase, SerialEnv
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions import NormalParamExtractor, OneHotCategorical
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.record.loggers import CSVLogger
from tqdm.auto import tqdm

from torchrl_protopool import keys
from torchrl_protopool.checkpoint import load_checkpoint, save_checkpoint, write_text_atomic
from torchrl_protopool.devices import resolve_device
from torchrl_protopool.envs import make_env
from torchrl_protopool.locking import run_lock
from torchrl_protopool.seeding import isolated_rng

__all__ = [
    "ENV_PRESETS",
    "PPOConfig",
    "build_actor_critic",
    "build_ppo_actor",
    "carracing_config",
    "halfcheetah_config",
    "load_ppo_teacher",
    "ppo_teacher_encoder",
    "train_ppo_teacher",
]


@dataclass
class PPOConfig:
    """PPO hyperparameters (defaults: rl-zoo's LunarLander PPO, 8 envs instead of 16).

    ``total_frames`` and ``frames_per_batch`` count agent steps, as TorchRL's collectors do
    (with an action repeat, ``frame_skip`` game frames each).
    """

    env_name: str = "LunarLander-v3"
    total_frames: int = 1_000_000
    num_envs: int = 8
    frames_per_batch: int = 8192
    ppo_epochs: int = 4
    minibatch_size: int = 64
    lr: float = 3e-4
    gamma: float = 0.999
    lmbda: float = 0.98
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    max_grad_norm: float = 0.5
    hidden: int = 64
    seed: int = 0
    checkpoint_every: int = 5
    arch: str = "mlp"
    frame_skip: int = 1  # action repeat, passed to the env factory when > 1
    # collect in 2 worker processes (MultiSyncCollector), each stepping half the envs and
    # running the policy: for slow envs such as CarRacing (a ParallelEnv spin-waits on a core)
    parallel: bool = False
    # the training envs' protocol, where the env has several (CarRacing: "paper", the reference
    # agent's training wrapper); the teacher is evaluated and distilled on the default env
    train_protocol: str | None = None

    def env_kwargs(self) -> dict:
        """Keyword arguments of this teacher's env factory."""
        return {"frame_skip": self.frame_skip} if self.frame_skip > 1 else {}

    def make_env(self) -> EnvBase:
        """One env of this teacher."""
        return make_env(self.env_name, **self.env_kwargs())

    def make_train_env(self) -> EnvBase:
        """One env as this teacher trains on it (``train_protocol``)."""
        protocol = {"protocol": self.train_protocol} if self.train_protocol else {}
        return make_env(self.env_name, **self.env_kwargs(), **protocol)


def carracing_config(**overrides) -> PPOConfig:
    """PPO settings for the CarRacing CNN on 2 CPU cores: action repeat 8 (the reference
    agent's), 375,000 agent steps (3M game frames), 4 envs, the reference agent's PPO update,
    trained on :func:`~torchrl_protopool.teachers.carracing.make_carracing`'s ``"train"``
    protocol (gymnasium's tile rewards, episodes ended after about 100 frames without a new
    tile, so that no frames go to the grass; the paper's clipped rewards left the first 90k
    agent steps without steering, docs/benchmarks.md); evaluated on gymnasium's reward."""
    defaults = dict(
        env_name="CarRacing-v3",
        arch="carracing_cnn",
        frame_skip=8,
        total_frames=375_000,
        num_envs=4,
        # the reference CarRacing PPO's update: ~2,000 steps per batch, 10 epochs of
        # minibatches of 128, lr 1e-3, clip 0.1 (here decayed linearly)
        frames_per_batch=2048,
        ppo_epochs=10,
        minibatch_size=128,
        lr=1e-3,
        clip_epsilon=0.1,
        gamma=0.99,
        lmbda=0.95,
        entropy_coeff=0.0,
        checkpoint_every=2,
        parallel=True,
        train_protocol="train",
    )
    return PPOConfig(**{**defaults, **overrides})


def halfcheetah_config(**overrides) -> PPOConfig:
    """PPO settings for MuJoCo's ``HalfCheetah-v5`` (6 action dimensions, 17-d observations;
    needs ``gymnasium[mujoco]``): 1M agent steps on 8 envs, batches of 4,096 steps, 5 epochs
    of minibatches of 256, gamma 0.99, lambda 0.95, no entropy bonus. The shipped
    ``halfcheetah-ppo`` teacher was trained with these on 2 CPU cores (about 25 minutes)."""
    defaults = dict(
        env_name="HalfCheetah-v5",
        total_frames=1_000_000,
        num_envs=8,
        frames_per_batch=4096,
        ppo_epochs=5,
        minibatch_size=256,
        lr=3e-4,
        gamma=0.99,
        lmbda=0.95,
        entropy_coeff=0.0,
    )
    return PPOConfig(**{**defaults, **overrides})


#: the PPO settings ``train-teacher`` uses per env (others: :class:`PPOConfig`'s, 1.5M steps)
ENV_PRESETS: dict[str, Callable[..., PPOConfig]] = {
    "CarRacing-v3": carracing_config,
    "HalfCheetah-v5": halfcheetah_config,
}


def build_actor_critic(env: EnvBase, cfg: PPOConfig) -> tuple[TensorDictModuleBase, TensorDictModuleBase]:
    """The actor and critic of ``cfg.arch`` for ``env``."""
    if cfg.arch == "carracing_cnn":
        from torchrl_protopool.teachers.carracing import build_carracing_actor_critic

        return build_carracing_actor_critic(env)
    if cfg.arch != "mlp":
        raise ValueError(f"unknown PPO architecture {cfg.arch!r}: 'mlp' or 'carracing_cnn'.")
    return build_ppo_actor(env, cfg.hidden), _build_critic(env, cfg.hidden)


def ppo_teacher_encoder(actor: TensorDictModuleBase, cfg: PPOConfig) -> TensorDictModuleBase | None:
    """The encoder :func:`~torchrl_protopool.wrap_teacher` needs (``None``: split automatically)."""
    if cfg.arch == "carracing_cnn":
        from torchrl_protopool.teachers.carracing import carracing_encoder

        return carracing_encoder(actor)
    return None


def build_ppo_actor(env: EnvBase, hidden: int = 64) -> ProbabilisticActor:
    """The teacher actor for ``env``: MLP(obs → hidden → hidden → head) + a distribution.

    Discrete specs get a (one-hot) categorical over logits, continuous ones a TanhNormal.
    """
    spec = env.action_spec
    obs_dim = env.observation_spec["observation"].shape[-1]
    discrete = isinstance(spec, (OneHot, Categorical))
    n_out = spec.space.n if discrete else 2 * spec.shape[-1]
    body: list[nn.Module] = [
        nn.Linear(obs_dim, hidden),
        nn.Tanh(),
        nn.Linear(hidden, hidden),
        nn.Tanh(),
        nn.Linear(hidden, n_out),
    ]
    if discrete:
        net = TensorDictModule(nn.Sequential(*body), in_keys=["observation"], out_keys=[keys.LOGITS])
        dist = OneHotCategorical if isinstance(spec, OneHot) else CategoricalDist
        return ProbabilisticActor(net, in_keys=[keys.LOGITS], spec=spec, distribution_class=dist, return_log_prob=True)
    net = TensorDictModule(
        nn.Sequential(*body, NormalParamExtractor()),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    return ProbabilisticActor(
        net,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
    )


def _build_critic(env: EnvBase, hidden: int) -> ValueOperator:
    obs_dim = env.observation_spec["observation"].shape[-1]
    mlp = MLP(in_features=obs_dim, out_features=1, num_cells=[hidden, hidden], activation_class=nn.Tanh)
    return ValueOperator(mlp, in_keys=["observation"])


def load_ppo_teacher(path: str | Path, env: EnvBase | None = None) -> TensorDictModuleBase:
    """Load a PPO teacher written by :func:`train_ppo_teacher` (or the bundled one).

    Args:
        path: a ``checkpoint.pt`` or a ``teacher.pt`` (actor weights + config only).
        env: the env the actor acts in; built from the stored config when omitted.
    """
    ckpt = load_checkpoint(path, ("teacher", "ppo_trainer"), required=("actor",), what="PPO teacher")
    cfg = PPOConfig(**ckpt.config)
    env = env if env is not None else cfg.make_env()
    actor, _ = build_actor_critic(env, cfg)
    actor.load_state_dict(ckpt.state["actor"])
    return actor.eval()


def _compact_optimizer_state(state: dict) -> dict:
    """Adam's moments in bfloat16, so that a CarRacing checkpoint (actor, critic, moments)
    stays small enough to commit between sessions (17 MB instead of 26 MB);
    ``Optimizer.load_state_dict`` casts them back to the parameters' dtype, so a resumed run
    differs from an uninterrupted one only by that rounding."""
    return {
        **state,
        "state": {
            i: {k: v.bfloat16() if k in ("exp_avg", "exp_avg_sq") else v for k, v in s.items()}
            for i, s in state["state"].items()
        },
    }


def _collector_workers(cfg: PPOConfig) -> int:
    """How many collector processes step the envs (2 with ``cfg.parallel``)."""
    workers = 2 if cfg.parallel else 1
    if cfg.num_envs % workers:
        raise ValueError(
            f"num_envs={cfg.num_envs} does not split over {workers} collector workers: use an even number."
        )
    return workers


@dataclass
class _Run:
    """One training run's pieces, shared by its steps (build, restore, update, save)."""

    cfg: PPOConfig
    out_dir: Path
    env: EnvBase
    actor: TensorDictModuleBase
    critic: TensorDictModuleBase
    loss_module: ClipPPOLoss
    advantage: GAE
    optim: torch.optim.Optimizer
    n_batches: int
    device: torch.device  # where the networks act and train; the envs step on the CPU
    start_batch: int = 0
    wall_s: float = 0.0  # the training time of the earlier sessions of a resumed run
    recent: list[float] = field(default_factory=list)  # the last 100 training episodes' returns

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoint.pt"


def _build_run(cfg: PPOConfig, out_dir: Path, workers: int, device: torch.device) -> _Run:
    """The envs of this process, the actor and critic on ``device``, the PPO loss, GAE and Adam."""
    env = SerialEnv(cfg.num_envs // workers, cfg.make_train_env)  # in the workers: one per worker
    actor, critic = build_actor_critic(env, cfg)
    with torch.no_grad():  # a dry run on a fake batch: shape errors show here, not in the collector
        td = env.fake_tensordict()
        actor(td)
        critic(td)
    # before the loss is built: ClipPPOLoss keeps its own references to the parameters
    actor, critic = actor.to(device), critic.to(device)
    loss_actor, loss_critic = actor, critic
    if cfg.arch == "carracing_cnn":
        from torchrl_protopool.teachers.carracing import carracing_loss_networks

        loss_actor, loss_critic = carracing_loss_networks(actor, critic)
    loss_module = ClipPPOLoss(
        loss_actor,
        loss_critic,
        clip_epsilon=cfg.clip_epsilon,
        entropy_coeff=cfg.entropy_coeff,
        normalize_advantage=True,
    )
    if cfg.arch == "carracing_cnn":  # the Beta samples in [0, 1]², mapped to the env's action after
        loss_module.set_keys(action="beta_action", sample_log_prob="beta_action_log_prob")
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=critic, average_gae=False)
    optim = torch.optim.Adam(loss_module.parameters(), lr=cfg.lr)
    n_batches = math.ceil(cfg.total_frames / cfg.frames_per_batch)
    return _Run(cfg, out_dir, env, actor, critic, loss_module, advantage, optim, n_batches, device)


#: the settings a run cannot change when it resumes (the envs and the networks' shapes)
_RESUME_INVARIANTS = ("env_name", "arch", "frame_skip", "num_envs", "train_protocol")


def _restore(run: _Run) -> None:
    """Resume from ``out_dir/checkpoint.pt`` when it exists, refusing changed settings."""
    if not run.checkpoint_path.exists():
        return
    ckpt = load_checkpoint(
        run.checkpoint_path, "ppo_trainer", required=("actor", "critic", "optim", "batch"), map_location=run.device
    )
    saved, cfg = ckpt.config, run.cfg
    # checkpoints from before train_protocol existed lack it: they trained on the default env
    changed = [
        k for k in _RESUME_INVARIANTS if saved.get(k) != getattr(cfg, k) and (k in saved or k == "train_protocol")
    ]
    if changed:
        raise ValueError(
            f"{run.checkpoint_path} was trained with "
            + ", ".join(f"{k}={saved.get(k)!r}" for k in changed)
            + f", not {', '.join(f'{k}={getattr(cfg, k)!r}' for k in changed)}: "
            "resume with the same settings, or train in another out_dir."
        )
    state = ckpt.state
    run.actor.load_state_dict(state["actor"])
    run.critic.load_state_dict(state["critic"])
    run.optim.load_state_dict(state["optim"])
    run.start_batch, run.wall_s = state["batch"], state.get("wall_s", 0.0)
    run.recent = list(state.get("recent_returns", []))


def _linear_lr_decay(optim: torch.optim.Optimizer, lr: float, n_batches: int, start_batch: int = 0) -> LambdaLR:
    """Batch ``i`` trains at ``lr * (1 - i / n_batches)``; stepped once after each batch.

    The rate depends on the batch index alone, so a resumed run sets it from the
    checkpoint's batch (``start_batch``) and follows the sequence an uninterrupted run would.
    """
    for group in optim.param_groups:
        group["initial_lr"] = lr  # the base rate, whatever a restored optimizer state holds
    return LambdaLR(optim, lambda i: 1.0 - i / n_batches, last_epoch=start_batch - 1)


def _build_collector(run: _Run, workers: int) -> Collector | MultiSyncCollector:
    """The collector of the batches still to train, seeded from the first one's index."""
    cfg = run.cfg
    collecting = dict(
        frames_per_batch=cfg.frames_per_batch,
        total_frames=(run.n_batches - run.start_batch) * cfg.frames_per_batch,
        auto_register_policy_transforms=False,
        # the policy acts on the training device, the envs step on the CPU, and the batch is
        # handed over where the update runs
        policy_device=run.device,
        env_device="cpu",
        storing_device=run.device,
    )
    if cfg.parallel:
        if not run.env.is_closed:
            run.env.close()
        worker_env = functools.partial(SerialEnv, cfg.num_envs // workers, cfg.make_train_env)
        # the update runs in this process while the workers wait: keep its threads (torchrl
        # would leave it max(1, threads − workers), i.e. 1 on 2 cores)
        threads = torch.get_num_threads()
        collector = MultiSyncCollector([worker_env] * workers, run.actor, num_threads=threads, **collecting)
    else:
        collector = Collector(run.env, run.actor, **collecting)
    collector.set_seed(cfg.seed + run.start_batch)
    # the collector reset its envs when it was built, before the seed: without a new reset the
    # first observations would be unseeded ones, and a run would not repeat
    collector.reset()
    return collector


def _ppo_update(run: _Run, data: TensorDictBase) -> TensorDictBase:
    """GAE on the batch, then ``ppo_epochs`` passes of shuffled minibatches; returns the
    last minibatch's losses."""
    cfg = run.cfg
    with torch.no_grad():
        run.advantage(data)
    flat = data.reshape(-1)
    params = list(run.loss_module.parameters())
    for _ in range(cfg.ppo_epochs):
        for idx in torch.randperm(flat.numel()).split(cfg.minibatch_size):
            losses = run.loss_module(flat[idx])
            loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            run.optim.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            run.optim.step()
    return losses


def _save(run: _Run, batch: int, wall_s: float) -> None:
    """``teacher.pt`` (the actor), then ``checkpoint.pt`` (everything a resumed run needs).

    In this order a kill between the two writes never leaves a checkpoint without its teacher:
    ``teacher.pt`` is at worst one save ahead, and the resumed run writes both again."""
    cfg = asdict(run.cfg)
    state = {
        "actor": run.actor.state_dict(),
        "critic": run.critic.state_dict(),
        "optim": _compact_optimizer_state(run.optim.state_dict()),
        "batch": batch,
        "recent_returns": run.recent,
        "frames": batch * run.cfg.frames_per_batch,
        "wall_s": wall_s,
    }
    save_checkpoint(run.out_dir / "teacher.pt", "teacher", cfg, {"actor": run.actor.state_dict()})
    save_checkpoint(run.checkpoint_path, "ppo_trainer", cfg, state)


def _train_batches(run: _Run, workers: int, progress: bool) -> float:
    """Collect and train the batches still to do, checkpointing every few; returns the
    seconds this session trained."""
    cfg = run.cfg
    scheduler = _linear_lr_decay(run.optim, cfg.lr, run.n_batches, run.start_batch)
    collector = _build_collector(run, workers)
    logger = CSVLogger(exp_name="ppo", log_dir=str(run.out_dir / "logs"))
    bar = tqdm(total=run.n_batches, initial=run.start_batch, desc="ppo", disable=not progress)
    t0 = time.time()
    for i, data in enumerate(collector, start=run.start_batch):
        losses = _ppo_update(run, data)
        scheduler.step()  # the next batch's rate
        collector.update_policy_weights_()
        done = data["next", "done"].squeeze(-1)
        run.recent = (run.recent + data["next", keys.EPISODE_REWARD][done].squeeze(-1).tolist())[-100:]
        mean_ret = sum(run.recent) / len(run.recent) if run.recent else float("nan")
        step = (i + 1) * cfg.frames_per_batch
        logger.log_scalar("train/return_mean100", mean_ret, step=step)
        logger.log_scalar("train/loss_objective", losses["loss_objective"].item(), step=step)
        bar.update(1)
        bar.set_postfix(ret100=f"{mean_ret:.1f}")
        if (i + 1) % cfg.checkpoint_every == 0 or i + 1 == run.n_batches:
            _save(run, i + 1, run.wall_s + time.time() - t0)
    collector.shutdown()
    bar.close()
    return time.time() - t0


def train_ppo_teacher(
    cfg: PPOConfig, out_dir: str | Path, progress: bool = True, device: torch.device | str | None = None
) -> tuple[TensorDictModuleBase, dict]:
    """Train (or resume training) a PPO teacher; returns the actor (on ``device``) and a summary dict.

    Writes ``out_dir/checkpoint.pt`` (everything needed to resume), ``out_dir/teacher.pt``
    (the actor and its config only: small enough to ship) and CSV logs. The learning rate
    decays linearly from ``cfg.lr`` to 0 over the batches.

    The run draws its randomness from torch's global generator seeded with ``cfg.seed``
    (``cfg.seed + batch`` from a resumed batch on) and restores the caller's generator
    afterwards, so the same settings give the same run and the caller's ``torch.rand``
    stream is untouched.

    Args:
        cfg: the PPO settings (the run's identity: a resume refuses other envs or networks).
        out_dir: where checkpoints, the teacher and the logs go; a run there is resumed.
        progress: show a tqdm bar over batches.
        device: where the actor acts and the networks train (default: cuda when available,
            else cpu); the envs step on the CPU. It is not part of the run's identity: a run
            may resume on another device, and the checkpoints load anywhere (``map_location``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = _collector_workers(cfg)
    device = resolve_device(device)
    with run_lock(out_dir), isolated_rng(cfg.seed):
        run = _build_run(cfg, out_dir, workers, device)
        _restore(run)
        # a resumed run continues on a stream of its own, since the one it stopped in is lost
        with isolated_rng(cfg.seed + run.start_batch if run.start_batch else None):
            elapsed = _train_batches(run, workers, progress)
    summary = {
        "frames": run.n_batches * cfg.frames_per_batch,
        "game_frames": run.n_batches * cfg.frames_per_batch * cfg.frame_skip,
        "wall_s": run.wall_s + elapsed,
        "train_return_mean100": sum(run.recent) / len(run.recent) if run.recent else None,
    }
    write_text_atomic(out_dir / "train_summary.json", json.dumps(summary, indent=2))
    return run.actor.eval(), summary
