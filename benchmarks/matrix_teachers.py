"""The Stable-Baselines3 teachers of the teacher matrix, trained here (minutes, CPU) and kept.

Each is a partly trained agent with a small network: what the matrix measures is a student's
fidelity to *its* teacher's behaviour, so a teacher need not be good, only of the shape users
bring (a Q-network, an unbounded Gaussian PPO actor, squashed SAC and TD3 actors, a 17-d TD3
humanoid that saturates). SB3 on CPU with a fixed seed trains the same agent again, but the
``.zip`` files are kept (small, under ``benchmarks/results/teacher_matrix/teachers``) so that
the matrix's numbers stay tied to the agents that made them.

    python benchmarks/matrix_teachers.py            # trains those missing, prints their facts
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

#: where the trained agents are kept
FOLDER = Path(__file__).parent / "results" / "teacher_matrix" / "teachers"


@dataclass(frozen=True)
class Sb3Teacher:
    """An SB3 agent: ``algo`` on the gymnasium ``env_id`` for ``steps`` env steps, seed 0."""

    algo: str
    env_id: str
    steps: int
    kwargs: dict = field(default_factory=dict)
    net: tuple[int, ...] = (64, 64)

    def spec(self, name: str) -> str:
        """The teacher spec the library loads (``sb3:ENV_ID:PATH``)."""
        return f"sb3:{self.env_id}:{FOLDER / f'{name}.zip'}"


#: the RL Zoo's DQN hyperparameters for Acrobot-v1
ZOO_DQN_ACROBOT = {
    "learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000, "learning_starts": 0,
    "target_update_interval": 250, "train_freq": 4, "gradient_steps": -1, "exploration_fraction": 0.12,
    "exploration_final_eps": 0.1,
}  # fmt: skip

SB3_TEACHERS: dict[str, Sb3Teacher] = {
    # a discrete PPO (its greedy action: the argmax of its logits); a DQN of SB3's defaults, or of
    # the RL Zoo's settings, still fell within 50,000 steps here (returns 9 and 19)
    "sb3-ppo-cartpole": Sb3Teacher("PPO", "CartPole-v1", 60_000),
    # a Q-network (SB3's QNetwork; its greedy action: the argmax of its Q-values), the RL Zoo's
    # Acrobot settings
    "sb3-dqn-acrobot": Sb3Teacher("DQN", "Acrobot-v1", 100_000, ZOO_DQN_ACROBOT, net=(256, 256)),
    # SB3's PPO Gaussian mean is unbounded: the env clips it (the library distils the clipped action)
    "sb3-ppo-hopper": Sb3Teacher("PPO", "Hopper-v5", 40_000, {"n_steps": 1_024, "batch_size": 64}),
    "sb3-sac-walker2d": Sb3Teacher("SAC", "Walker2d-v5", 12_000, {"learning_starts": 1_000}),
    "sb3-td3-bipedal": Sb3Teacher("TD3", "BipedalWalker-v3", 15_000, {"learning_starts": 1_000}),
    # 17 action dimensions in ±0.4; a TD3 actor early in training sits at its bounds (bang-bang)
    "sb3-td3-humanoid": Sb3Teacher("TD3", "Humanoid-v5", 10_000, {"learning_starts": 1_000}),
}


def train(name: str) -> Path:
    """The agent's ``.zip`` (trained now if missing); its training facts beside it."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import Logger

    spec = SB3_TEACHERS[name]
    path = FOLDER / f"{name}.zip"
    if path.exists():
        return path
    FOLDER.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    policy_kwargs = {"net_arch": list(spec.net)}
    model = getattr(sb3, spec.algo)(
        "MlpPolicy", spec.env_id, seed=0, verbose=0, policy_kwargs=policy_kwargs, **spec.kwargs
    )
    model.set_logger(Logger(folder=None, output_formats=[]))  # else SB3 makes a log folder under /tmp
    model.learn(spec.steps)
    model.save(path)
    facts = {"algo": spec.algo, "env": spec.env_id, "steps": spec.steps, "seconds": time.perf_counter() - t0}
    path.with_suffix(".json").write_text(json.dumps(facts | {"kwargs": spec.kwargs, "net": spec.net}, indent=2))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", nargs="+", default=list(SB3_TEACHERS), choices=list(SB3_TEACHERS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name in args.teachers:
        print(name, train(name), flush=True)


if __name__ == "__main__":
    main()
