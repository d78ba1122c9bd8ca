"""evaluate / run_episodes on batched real envs."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_protopool import SharedPWNet, SpecMismatchError, evaluate, make_env
from torchrl_protopool.evaluation import EpsilonRandomAction, mean_se, run_episodes


def test_mean_se():
    assert mean_se([1.0, 3.0]) == (2.0, 1.0)
    assert mean_se([5.0]) == (5.0, None)


def test_evaluate_teacher_and_student(teacher, dataset):
    student = SharedPWNet(teacher, 8, 2)
    results = evaluate(
        lambda: make_env("LunarLander-v3"),
        {"teacher": teacher.actor, "student": student},
        episodes=3,
        seed=5,
        teacher=teacher,
        dataset=dataset,
        num_envs=2,
        progress=False,
    )
    t, s = results["teacher"], results["student"]
    assert t["episodes"] == s["episodes"] == 3 and len(t["returns"]) == 3
    assert "fidelity" not in t
    assert 0.0 <= s["fidelity"]["accuracy"] <= 1.0 and s["fidelity"]["states"] == s["steps"]
    assert s["fidelity"]["dataset_states"] == len(dataset)
    assert s["return_ratio"] == pytest.approx(s["return_mean"] / t["return_mean"])
    # same seed, same episodes: a deterministic teacher scores the same again
    again = run_episodes(lambda: make_env("LunarLander-v3"), teacher.actor, 3, seed=5, num_envs=2)
    assert again["returns"] == t["returns"]


def test_the_return_ratio_stays_below_one_for_a_worse_student_of_a_negative_teacher():
    """Acrobot-like returns: a plain quotient would rank the worse student above its teacher."""
    from torchrl_protopool.evaluation import return_ratio

    assert return_ratio({"return_mean": 150.0}, {"return_mean": 200.0}) == pytest.approx(0.75)
    assert return_ratio({"return_mean": -500.0}, {"return_mean": -100.0}) == pytest.approx(-3.0)
    assert return_ratio({"return_mean": -80.0}, {"return_mean": -100.0}) == pytest.approx(1.2)
    assert return_ratio({"return_mean": 5.0}, {"return_mean": 0.0}) is None


def test_evaluating_on_the_wrong_env_is_explained(teacher):
    student = SharedPWNet(teacher, 4, 2)
    with pytest.raises(SpecMismatchError):
        run_episodes(lambda: make_env("LunarLanderContinuous-v3"), student, 1)


def test_bundled_teacher_is_good(teacher):
    """The shipped demo teacher: mean return ≥ 200 over 20 episodes (deterministic actions)."""
    res = run_episodes(lambda: make_env("LunarLander-v3"), teacher.actor, 20, seed=10_000)
    assert res["return_mean"] >= 200, res["returns"]


def test_dataset_fidelity_against_executed_actions(teacher, tmp_path):
    from torchrl_protopool import collect_teacher_dataset
    from torchrl_protopool.evaluation import dataset_fidelity

    data = collect_teacher_dataset(
        make_env("LunarLander-v3"), teacher, 1, tmp_path / "eps", epsilon=0.5, seed=4, progress=False
    )
    fid = dataset_fidelity(teacher.actor, teacher, data)  # the teacher against itself
    assert fid["dataset_accuracy"] == 1.0  # its greedy labels
    assert 0.4 < fid["dataset_executed_accuracy"] < 0.9  # epsilon 0.5: ~5/8 of executed actions are greedy


def test_epsilon_random_actions_keep_the_policy_choice(teacher):
    spec = teacher.action_spec
    greedy = torch.nn.functional.one_hot(torch.zeros(2000, dtype=torch.long), 4)
    noisy = EpsilonRandomAction(spec, 0.5)(TensorDict({"action": greedy.clone()}, [2000]))
    assert torch.equal(noisy["greedy_action"], greedy)
    changed = (noisy["action"].argmax(-1) != 0).float().mean().item()
    assert 0.3 < changed < 0.45  # half are random, of which 3/4 differ from action 0
    assert noisy["action"].sum(-1).eq(1).all()  # still one-hot
    assert torch.equal(EpsilonRandomAction(spec, 0.0)(TensorDict({"action": greedy.clone()}, [2000]))["action"], greedy)
    # the teacher as its own student: noise changes what is executed, not its agreement
    res = run_episodes(lambda: make_env("LunarLander-v3"), teacher.actor, 2, seed=3, teacher=teacher, epsilon=0.3)
    assert res["fidelity"]["accuracy"] == 1.0
    with pytest.raises(ValueError, match="epsilon"):
        EpsilonRandomAction(spec, 1.5)


def test_run_episodes_keeps_the_thread_count(teacher, monkeypatch):
    import torchrl

    # as in a worker that imported torchrl with 2 threads and then chose 1
    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_episodes(lambda: make_env("LunarLander-v3"), teacher.actor, 2, seed=0)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)


def test_a_student_split_across_devices_is_refused_clearly(teacher):
    """Its head on one device, the teacher's encoder on another: a message that says how to
    move it, before any episode (the meta device stands in for a GPU on a CPU-only machine)."""
    student = SharedPWNet(teacher, 4, 1)
    assert student.device.type == "cpu"
    student.head.to("meta")
    with pytest.raises(ValueError, match=r"head is on meta but its encoder .* on cpu: move the whole policy"):
        run_episodes(lambda: make_env("LunarLander-v3"), student, 1)


def test_counters_are_added_once_and_only_where_missing():
    """A user's env that already counts steps (or sums rewards) keeps its own transform; one
    with neither gets both; an env of the project is left as it is."""
    from torchrl.envs import GymEnv, StepCounter, TransformedEnv

    from torchrl_protopool.envs import has_counters, make_env, with_counters

    own = with_counters(TransformedEnv(GymEnv("CartPole-v1"), StepCounter()))
    assert has_counters(own) and sum(isinstance(t, StepCounter) for t in own.transform) == 1
    bare = GymEnv("CartPole-v1")
    assert not has_counters(bare) and has_counters(with_counters(bare))
    ours = make_env("CartPole-v1")
    assert with_counters(ours) is ours and len(ours.transform) == 2
    rollout = own.rollout(5)
    assert rollout["next", "step_count"][-1].item() == 5 and ("next", "episode_reward") in rollout.keys(True)


def test_a_users_env_without_the_counters_evaluates(teacher):
    """An env the library did not build (no RewardSum, no StepCounter) is evaluated as it is:
    the counters the evaluation reads are added, not assumed."""
    from torchrl.envs import GymEnv

    res = run_episodes(lambda: GymEnv("LunarLander-v3"), teacher.actor, 2, seed=3)
    assert res["episodes"] == 2 and len(res["returns"]) == 2 and res["steps"] > 0


def test_the_closed_loop_gate_judges_the_return_beyond_the_noise():
    from torchrl_protopool.training import ClosedLoopGate

    gate = ClosedLoopGate()
    teacher = {"return_mean": 200.0, "return_se": 5.0, "episodes": 10}
    assert not gate.judge(teacher, {"return_mean": 150.0, "return_se": 5.0, "episodes": 10})["passed"]
    assert gate.judge(teacher, {"return_mean": 195.0, "return_se": 5.0, "episodes": 10})["passed"]
    # too noisy to tell: the point estimate decides (judge_in_env plays more episodes first)
    noisy = gate.judge(teacher, {"return_mean": 150.0, "return_se": 40.0, "episodes": 10})
    assert noisy["verdict"] == "inconclusive" and not noisy["passed"] and "too noisy to be sure" in noisy["message"]
    close = gate.judge(teacher, {"return_mean": 190.0, "return_se": 40.0, "episodes": 10})
    assert close["verdict"] == "inconclusive" and close["passed"]
    within = gate.judge(teacher, {"return_mean": 195.0, "return_se": 2.0, "episodes": 10})
    assert within["verdict"] == "within" and within["passed"]
    one = gate.judge({"return_mean": 200.0, "return_se": None, "episodes": 1, "returns": [200.0]},
                     {"return_mean": 195.0, "return_se": None, "episodes": 1, "returns": [195.0]})  # fmt: skip
    assert one["shortfall_se"] is None and one["verdict"] == "inconclusive" and one["passed"]
    # negative returns: 30% worse is short whatever the sign
    below = gate.judge({"return_mean": -100.0, "return_se": 2.0, "episodes": 10},
                       {"return_mean": -130.0, "return_se": 2.0, "episodes": 10})  # fmt: skip
    assert not below["passed"] and below["shortfall"] == pytest.approx(0.3) and "30% short" in below["message"]
    assert gate.judge(teacher, {"return_mean": 260.0, "return_se": 5.0, "episodes": 10})["shortfall"] < 0  # better


def test_the_closed_loop_gate_pairs_the_same_seeded_episodes():
    """Episodes whose luck both policies share: unpaired, a 15% shortfall is within the noise;
    paired, the per-episode differences are all 30 ± 2 and it is not."""
    from torchrl_protopool.evaluation import mean_se
    from torchrl_protopool.training import ClosedLoopGate

    starts = [100.0, 300.0, 150.0, 250.0, 200.0, 200.0]
    diffs = [28.0, 32.0, 30.0, 29.0, 31.0, 30.0]
    teacher = dict(zip(("return_mean", "return_se"), mean_se(starts), strict=True), returns=starts, episodes=6)
    ours = [t - d for t, d in zip(starts, diffs, strict=True)]
    student = dict(zip(("return_mean", "return_se"), mean_se(ours), strict=True), returns=ours, episodes=6)
    paired = ClosedLoopGate().judge(teacher, student)
    unpaired = ClosedLoopGate().judge(teacher, {k: v for k, v in student.items() if k != "returns"})
    assert paired["shortfall"] == pytest.approx(unpaired["shortfall"]) == pytest.approx(0.15)
    assert paired["shortfall_se"] < 0.01 < 0.1 < unpaired["shortfall_se"]
    assert unpaired["verdict"] == "inconclusive" and paired["verdict"] == "short" and not paired["passed"]
    lenient = ClosedLoopGate(ratio=0.8)  # 15% short is within 20%
    assert lenient.judge(teacher, student)["passed"]


def _episodes(returns: list[float], states: int = 0, mse: float | None = None) -> dict:
    mean, se = mean_se(returns)
    out = {"returns": returns, "return_mean": mean, "return_se": se, "episodes": len(returns), "steps": 10}
    return out | ({"fidelity": {"mse": mse, "states": states, "dataset_mse": 0.5}} if mse is not None else {})


def test_the_closed_loop_gate_plays_more_episodes_until_it_can_tell():
    """Inconclusive on 10 episodes: the episodes double until the verdict is resolved, or up to
    ``max_episodes`` (the point estimate then decides); the results are merged in order."""
    from torchrl_protopool.training import ClosedLoopGate

    def player(offset: float, noise: float):
        asked = []

        def play(n: int, batch: int) -> tuple[dict, dict]:
            asked.append((n, batch))
            teacher = [100.0 + 10 * (i % 3) + batch for i in range(n)]
            student = [t - offset + noise * (-1) ** i for i, t in enumerate(teacher)]
            return _episodes(teacher), _episodes(student, states=n, mse=0.01 * (batch + 1))

        return play, asked

    gate = ClosedLoopGate(drift=None)
    play, asked = player(offset=35.0, noise=40.0)  # 32% short ± 40 per episode: short, once 20 episodes tell
    teacher, student, report = gate.judge_in_env(play, 10)
    assert asked == [(10, 0), (10, 1)] and report["verdict"] == "short" and not report["passed"]
    assert student["episodes"] == report["episodes"] == 20 == len(student["returns"]) and student["steps"] == 20
    assert teacher["returns"][9:11] == [100.0, 101.0] and student["returns"][10] == 101.0 - 35.0 + 40.0  # in order
    assert student["return_mean"] == pytest.approx(sum(student["returns"]) / 20)
    assert student["fidelity"]["mse"] == pytest.approx(0.015) and student["fidelity"]["states"] == 20
    assert student["fidelity"]["dataset_mse"] == 0.5  # the first batch's, on the teacher's dataset
    play, asked = player(offset=5.0, noise=40.0)  # 5% short: within, but never resolved at this noise
    *_, report = gate.judge_in_env(play, 10)
    assert asked == [(10, 0), (10, 1), (20, 2)] and report["episodes"] == 40
    assert report["verdict"] == "inconclusive" and report["passed"]
    play, asked = player(offset=5.0, noise=1.0)  # resolved at once: nothing more played
    assert gate.judge_in_env(play, 10)[2]["verdict"] == "within" and asked == [(10, 0)]
    play, asked = player(offset=5.0, noise=40.0)
    ClosedLoopGate(max_episodes=10).judge_in_env(play, 10)
    assert asked == [(10, 0)]


def test_the_closed_loop_gate_flags_a_continuous_student_that_drifts_off_the_teachers_states():
    """As good a return on these episodes, but 40x the MSE on its own states: flagged, with
    both errors in the message; the same MSE on both kinds of states passes; a discrete
    student's disagreement on its own states is reported, not judged."""
    from torchrl_protopool.training import ClosedLoopGate

    gate = ClosedLoopGate()
    teacher = {"return_mean": 200.0, "return_se": 5.0, "episodes": 10}
    drifting = gate.judge(teacher, teacher | {"fidelity": {"mse": 0.14}}, offline_error=0.0035)
    assert drifting["drift"] and not drifting["passed"] and "drifts off" in drifting["message"]
    assert drifting["on_policy_error"] == pytest.approx(0.14) and "0.14" in drifting["message"]
    by_dataset = gate.judge(teacher, teacher | {"fidelity": {"mse": 0.14, "dataset_mse": 0.0035}})
    assert by_dataset["offline_error"] == pytest.approx(0.0035) and not by_dataset["passed"]
    steady = gate.judge(teacher, teacher | {"fidelity": {"mse": 0.004}}, offline_error=0.0035)
    assert steady["passed"] and not steady["drift"]
    assert ClosedLoopGate(drift=None).judge(teacher, teacher | {"fidelity": {"mse": 0.14}}, 0.0035)["passed"]
    assert "drift" not in gate.judge(teacher, teacher | {"fidelity": {"mse": 0.14}})  # no offline error known
    discrete = gate.judge(teacher, teacher | {"fidelity": {"accuracy": 0.6, "dataset_accuracy": 0.99}})
    assert discrete["passed"] and "drift" not in discrete and discrete["on_policy_fidelity"]["accuracy"] == 0.6


def test_a_run_with_evaluation_warns_from_the_env_not_from_the_held_out_error(teacher, dataset, tmp_path):
    """Where the student is evaluated, the warning says what it does in the env; the held-out
    comparison is still reported."""
    import warnings

    from torchrl_protopool import DistillConfig
    from torchrl_protopool.training import ClosedLoopGate, LowFidelityWarning
    from torchrl_protopool.workflows import distill_run

    config = DistillConfig(epochs=1, freeze_last=0, val_fraction=0.34, init="random")  # barely trained
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = distill_run(tmp_path, teacher, dataset, config, env_factory=lambda: make_env("LunarLander-v3"),
                          eval_episodes=2, closed_loop=ClosedLoopGate(max_episodes=4), logger=None,
                          progress=False)  # fmt: skip
    closed, student = run.metrics["closed_loop_gate"], run.metrics["student"]
    lows = [str(w.message) for w in caught if issubclass(w.category, LowFidelityWarning)]
    # 2 episodes, and 2 more where they could not tell: all of them in the student's figures
    assert "fidelity_gate" in run.metrics and closed["episodes"] in (2, 4)
    teacher_returns = run.metrics["teacher"]["returns"]
    assert student["episodes"] == len(student["returns"]) == len(teacher_returns) == closed["episodes"]
    assert student["return_ratio"] == pytest.approx(student["return_mean"] / run.metrics["teacher"]["return_mean"])
    assert lows == ([] if closed["passed"] else [closed["message"]])  # the env's verdict, and only it
