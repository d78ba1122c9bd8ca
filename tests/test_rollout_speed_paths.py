"""The fast rollout paths give what the TorchRL paths they replace give: a collection stepped
by a ``DirectCollector`` stores the dataset TorchRL's ``Collector`` stores, and an evaluation on
gymnasium's vector env plays the episodes of TorchRL's ``SerialEnv`` (real envs, small runs)."""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from tensordict.nn import TensorDictModule
from torchrl.envs import ExplorationType, GymWrapper, SerialEnv

from torchrl_protopool import SharedPWNet, collect_teacher_dataset, make_env
from torchrl_protopool.data import collectors, vector_envs
from torchrl_protopool.data.episodes import counted_env, run_episodes
from torchrl_protopool.data.frames import framed
from torchrl_protopool.data.vector_envs import (
    DirectCollector,
    EpisodeBudget,
    direct_collector,
    gym_vector_env,
    serial_seeded_env,
)

_LL = functools.partial(make_env, "LunarLander-v3")
_CONTINUOUS = functools.partial(make_env, "LunarLanderContinuous-v3")
_PIXELS = functools.partial(make_env, "LunarLander-v3", from_pixels=True)


def _stepped_directly(monkeypatch, direct: bool) -> list[bool]:
    """Spy on (or, with ``direct`` False, turn off) the collection's ``DirectCollector``: the
    list records, per collection, whether it was used."""
    used = []

    def spy(*args, **kwargs):
        made = direct_collector(*args, **kwargs) if direct else None
        used.append(made is not None)
        return made

    monkeypatch.setattr(collectors, "direct_collector", spy)
    return used


@pytest.mark.parametrize(
    ("factory", "which", "frame_size"),
    [(_LL, "teacher", None), (_CONTINUOUS, "continuous_teacher", None), (_PIXELS, "teacher", (20, 30))],
)
def test_direct_collection_stores_the_collectors_dataset(factory, which, frame_size, request, monkeypatch, tmp_path):
    """Every stored tensor (the frames too), the labels (one labelling pass over the stored
    rows, either way) and meta.json are the same, byte for byte, whichever steps the envs."""
    teacher = request.getfixturevalue(which)
    saved = {}
    for direct in (True, False):
        used = _stepped_directly(monkeypatch, direct)
        path = tmp_path / str(direct)
        saved[direct] = collect_teacher_dataset(factory, teacher, 5 if frame_size is None else 3, path, seed=4,
                                                num_envs=3, frame_size=frame_size, progress=False)  # fmt: skip
        assert used == [direct]
    fast, slow = saved[True], saved[False]
    assert fast.meta == slow.meta and len(fast) == len(slow) > 0
    for key in slow.all_rows.keys(True, True):
        assert torch.equal(fast.all_rows[key], slow.all_rows[key]), key
    for file in sorted(p.relative_to(slow.path) for p in slow.path.rglob("*") if p.is_file()):
        assert (fast.path / file).read_bytes() == (slow.path / file).read_bytes(), file


def test_exploring_collections_keep_the_collector(teacher, monkeypatch):
    """A teacher that samples, or executes epsilon-random actions, draws from torch's
    generator as the Collector calls it: those collections stay on the Collector."""
    used = _stepped_directly(monkeypatch, direct=True)
    collect_teacher_dataset(
        _LL, teacher, 2, seed=1, num_envs=2, exploration_type=ExplorationType.RANDOM, progress=False
    )
    collect_teacher_dataset(_LL, teacher, 2, seed=1, num_envs=2, epsilon=0.1, progress=False)
    assert used == []  # direct_collector is only asked for deterministic acting


def test_direct_collector_applies_only_where_its_rows_are_the_collectors(teacher):
    """Only on a gymnasium vector env carrying just the counters (and a collection's frames),
    for a policy that reads observations only."""
    probe = _LL()
    env = gym_vector_env(probe, 2, EpisodeBudget(2))
    assert isinstance(direct_collector(env, teacher.actor, 4, 1, torch.device("cpu")), DirectCollector)
    reads_more = TensorDictModule(torch.nn.Identity(), in_keys=["step_count"], out_keys=["action"])
    assert direct_collector(env, reads_more, 4, 1, torch.device("cpu")) is None
    framed_env = gym_vector_env(_PIXELS(), 2, EpisodeBudget(2), (20, 30))  # a collection's frames
    assert isinstance(direct_collector(framed_env, teacher.actor, 4, 1, torch.device("cpu")), DirectCollector)
    outside = framed(gym_vector_env(_PIXELS(), 2, EpisodeBudget(2)), (20, 30))  # a transform of the user's own
    assert direct_collector(outside, teacher.actor, 4, 1, torch.device("cpu")) is None
    serial = SerialEnv(2, functools.partial(counted_env, _LL))
    assert direct_collector(serial, teacher.actor, 4, 1, torch.device("cpu")) is None
    makers = [functools.partial(gymnasium.make, "LunarLander-v3")] * 2
    users = gymnasium.vector.SyncVectorEnv(makers, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    theirs = counted_env(lambda: GymWrapper(users, categorical_action_encoding=True))  # not one of gym_vector_env's
    assert direct_collector(theirs, teacher.actor, 4, 1, torch.device("cpu")) is None
    for made in (env, framed_env, outside, theirs, probe):
        made.close()


def test_vector_envs_shrink_the_frames_shrink_pixels_stores():
    """Shrunk in each gymnasium env (GymShrinkPixels), the frames of a vector env are those
    ShrinkPixels makes around it, step after step, and only the stored size is stacked."""
    inside = gym_vector_env(_PIXELS(), 2, EpisodeBudget(2), (20, 30))
    outside = framed(gym_vector_env(_PIXELS(), 2, EpisodeBudget(2)), (20, 30))
    assert inside.observation_spec == outside.observation_spec
    a, b = inside.reset(seed=3), outside.reset(seed=3)
    torch.manual_seed(0)
    for step in range(4):
        assert torch.equal(a["frame"], b["frame"]) and torch.equal(a["observation"], b["observation"]), step
        action = inside.action_spec.rand()
        a = inside.step(a.set("action", action))["next"]
        b = outside.step(b.set("action", action))["next"]
    assert a["frame"].float().std() > 0
    inside.close()
    outside.close()


_EVALUATIONS = [
    {},  # deterministic: a DirectCollector plays them
    {"labelled": True},
    {"student": True, "labelled": True},
    {"exploration_type": ExplorationType.RANDOM},  # the Collector, on the vector env
    {"epsilon": 0.2, "labelled": True},
]


@pytest.mark.parametrize("kwargs", _EVALUATIONS)
def test_evaluation_on_vector_envs_plays_the_serial_envs_episodes(kwargs, teacher, monkeypatch):
    """run_episodes seeds gymnasium's vector env as SerialEnv.set_seed seeds its envs: the
    same episodes, returns, steps and fidelity as on the SerialEnv it replaces (5 episodes on
    3 envs: their quotas differ)."""
    kwargs = dict(kwargs)
    torch.manual_seed(0)
    policy = SharedPWNet(teacher, 8, 2) if kwargs.pop("student", False) else teacher.actor
    if kwargs.pop("labelled", False):
        kwargs["teacher"] = teacher
    vector = run_episodes(_LL, policy, 5, seed=10_000, num_envs=3, **kwargs)
    monkeypatch.setattr(vector_envs, "gym_vector_env", lambda *args, **kw: None)  # SerialEnv, as before
    serial = run_episodes(_LL, policy, 5, seed=10_000, num_envs=3, **kwargs)
    assert vector == serial and vector["episodes"] == 5


def test_serial_seeded_vector_envs_start_where_the_serial_env_starts():
    factory = functools.partial(counted_env, _LL)
    vector = serial_seeded_env(factory, 7, [1, 1, 1])
    serial = SerialEnv(3, factory)
    serial.set_seed(7)
    assert not isinstance(vector, SerialEnv)
    assert torch.equal(vector.reset()["observation"], serial.reset()["observation"])
    vector.close()
    serial.close()


def test_the_speed_scripts_write_ratios_to_both_floors(tmp_path):
    """``benchmarks/collect_speed.py`` and ``eval_speed.py`` at a tiny size: every row holds
    its ratio to the single-env loop and to the vector loop of as many envs."""
    import collect_speed
    import eval_speed

    tiny = ["--episodes", "2", "--num-envs", "2", "--repeats", "1", "--out", str(tmp_path)]
    for script, name, kinds in (
        (collect_speed, "collect_speed", ["no_pixels"]),
        (eval_speed, "eval_speed", ["plain", "labelled"]),
    ):
        results = script.main(tiny)
        assert (tmp_path / f"{name}.json").is_file() and (tmp_path / f"{name}.png").is_file()
        assert list(results["summary"]) == kinds
        for kind in kinds:
            row = results["summary"][kind]["2"]
            assert row["envs"] == 2 and row["ratio"] > 0 and row["ratio_vector"] > 0


def test_the_speed_summary_gives_the_ratio_of_the_best_repeats_beside_the_mean():
    """A repeat the machine slowed lowers the mean of the per-repeat ratios, not the best-of one."""
    import collect_speed

    rows = [{"envs": 4, "collect_fps": fps, "vector_fps": floor} for fps, floor in ((90, 100), (40, 80))]
    rows = [r | collect_speed.ratios(r["collect_fps"], r) for r in rows]
    summary = collect_speed.summarise(rows, "collect_fps")
    assert summary["ratio_vector"] == pytest.approx((0.9 + 0.5) / 2)
    assert summary["ratio_vector_best"] == pytest.approx(90 / 100) and "ratio_best" not in summary


class _DictCartPole(CartPoleEnv):
    """CartPole observed as a gymnasium ``Dict`` of two boxes (an env, not a wrapper: one
    ``gymnasium.make`` rebuilds from its spec)."""

    def __init__(self) -> None:
        super().__init__()
        box = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({"pos": box, "vel": box})

    def reset(self, **kwargs) -> tuple:
        obs, info = super().reset(**kwargs)
        return self._split(obs), info

    def step(self, action) -> tuple:
        obs, *rest = super().step(action)
        return self._split(obs), *rest

    @staticmethod
    def _split(obs: np.ndarray) -> dict:
        return {"pos": obs[:2].astype(np.float32), "vel": obs[2:].astype(np.float32)}


class _TwoInputs(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.body, self.out = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh()), torch.nn.Linear(16, 2)

    def forward(self, pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(torch.cat([pos, vel], -1)))


def test_direct_collection_of_a_dict_observation_stores_the_collectors_dataset(monkeypatch, tmp_path):
    """A registered env with a ``Dict`` observation space steps directly too (its observations
    read through the wrapper), into the Collector's dataset."""
    from torchrl.envs import GymEnv
    from torchrl.modules import QValueActor

    from torchrl_protopool import wrap_teacher

    if "DictCartPole-v0" not in gymnasium.registry:
        gymnasium.register("DictCartPole-v0", entry_point=_DictCartPole, max_episode_steps=500)
    torch.manual_seed(0)
    env = GymEnv("DictCartPole-v0")
    teacher = wrap_teacher(QValueActor(_TwoInputs(), in_keys=["pos", "vel"], spec=env.action_spec), env=env)
    saved = {}
    for direct in (True, False):
        used = _stepped_directly(monkeypatch, direct)
        factory = functools.partial(GymEnv, "DictCartPole-v0")
        saved[direct] = collect_teacher_dataset(factory, teacher, 4, tmp_path / str(direct), seed=2, num_envs=3,
                                                progress=False)  # fmt: skip
        assert used == [direct]
    fast, slow = saved[True], saved[False]
    assert len(fast) == len(slow) > 0 and {"pos", "vel"} <= set(slow.all_rows.keys())
    for key in slow.all_rows.keys(True, True):
        assert torch.equal(fast.all_rows[key], slow.all_rows[key]), key
