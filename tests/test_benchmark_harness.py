"""The Table 1 / Table 2 harness on a tiny budget: well-formed, resumable results."""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import pytest
import torch
from harness import (
    ACTING,
    Job,
    ModelSpec,
    aggregate,
    collect_exploration,
    parse_key_value,
    plan_jobs,
    run_protocol,
    seed_file,
    write_table,
)
from torchrl.envs import ExplorationType

from torchrl_protopool import TeacherDataset
from torchrl_protopool.teachers import load_named_teacher


def test_harness_tiny_run(tmp_path):
    quick = {"epochs": 2, "freeze_last": 0, "batch_size": 64}
    models = [
        ModelSpec("Shared-PW-Net P8-S2 kmeans", "shared", 8, 2, config=quick),
        ModelSpec("PW-Net", "pwnet", config=quick),
        ModelSpec("PW-Net*", "pwnet_star", slots=1, final_push=True, config=quick),
        ModelSpec("BC-MLP", "bc_mlp", config=quick),
        ModelSpec("Shared-PW-Net P8-S2 chosen prototypes", "chosen", 8, 2, config=quick),
    ]
    rows = run_protocol("demo", models, seeds=1, episodes=2, out_dir=tmp_path, dataset_episodes=2, workers=1)
    assert sorted(r["model"] for r in rows) == sorted(["teacher", *(m.name for m in models)])
    table = aggregate(rows, discrete=True)
    write_table(table, tmp_path, "table1", "tiny", discrete=True)
    saved = json.loads((tmp_path / "table1.json").read_text())
    assert saved[0]["model"] == "teacher"
    for row in saved:
        assert {"model", "return_mean", "return_se", "seeds"} <= row.keys()
        if row["model"] != "teacher":
            assert 0.0 <= row["accuracy"] <= 1.0 and 0.0 <= row["dataset_accuracy"] <= 1.0
    assert (tmp_path / "table1.md").read_text().count("\n| ") == len(models) + 2  # header + teacher + models
    assert (tmp_path / "table1.png").stat().st_size > 0
    # a second run finds every per-seed result on disk and trains nothing
    again = run_protocol("demo", models, seeds=1, episodes=2, out_dir=tmp_path, dataset_episodes=2, workers=1)
    assert sorted(json.dumps(r, sort_keys=True) for r in again) == sorted(json.dumps(r, sort_keys=True) for r in rows)
    with pytest.raises(ValueError, match=re.escape("evaluated over 2 episodes in env {}, not 3")):
        run_protocol("demo", models, seeds=1, episodes=3, out_dir=tmp_path, dataset_episodes=2, workers=1)
    # another evaluation env on the same dataset (as CarRacing's two protocols): nothing collected again
    other = tmp_path / "frame_skip_2"
    kwargs = {"out_dir": other, "workers": 1, "data_dir": tmp_path / "data", "eval_env": {"frame_skip": 2}}
    skipped = run_protocol("demo", models[:1], seeds=1, episodes=2, **kwargs)
    assert not (other / "data").exists() and all(r["eval_env"] == {"frame_skip": 2} for r in skipped)
    returns = {r["model"]: r["returns"] for r in rows}
    assert all(r["returns"] != returns[r["model"]] for r in skipped)  # same episode seeds, another env
    with pytest.raises(ValueError, match=re.escape("in env {'frame_skip': 2}, not 2 in {}")):
        run_protocol("demo", models[:1], seeds=1, episodes=2, **{**kwargs, "eval_env": None})
    assert parse_key_value("protocol=paper") == ("protocol", "paper")
    assert parse_key_value("frame_skip=2") == ("frame_skip", 2)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_key_value("paper")
    # the chosen prototypes: pinned, untrained, on states evenly spaced through the dataset
    dataset = TeacherDataset.load(tmp_path / "data")
    chosen, _ = models[-1].build(load_named_teacher("demo")[0], dataset)
    rows = chosen.head.prototype_index.tolist()
    assert rows[0] == 0 and rows[-1] == len(dataset) - 1 and len(set(rows)) == 8 and not chosen.head.train_prototypes
    assert torch.equal(chosen.head.prototypes, dataset.latents(rows))


def test_harness_sampling_protocol(tmp_path):
    spec = ModelSpec("Shared-PW-Net P8-S2 kmeans", "shared", 8, 2, config={"epochs": 1, "freeze_last": 0})
    kwargs = {"dataset_episodes": 2, "workers": 1, "exploration_type": ACTING["sample"]}
    assert run_protocol("demo", [spec], seeds=1, episodes=2, out_dir=tmp_path, collect_only=True, **kwargs) == []
    assert (tmp_path / "data" / "meta.json").exists() and not (tmp_path / "runs").exists()
    rows = run_protocol("demo", [spec], seeds=1, episodes=2, out_dir=tmp_path, **kwargs)
    assert TeacherDataset.load(tmp_path / "data").explored  # the teacher sampled while collecting
    student = next(r for r in rows if r["model"] == spec.name)
    assert 0.0 <= student["fidelity"]["dataset_executed_accuracy"] <= 1.0
    table = aggregate(rows, discrete=True)
    assert "dataset_executed_accuracy" in table[1]


def test_continuous_table_reports_the_papers_per_episode_mse(tmp_path):
    def row(model: str, seed: int, ret: float, mse: float | None = None, states: int = 0) -> dict:
        fidelity = {} if mse is None else {"fidelity": {"mse": mse, "states": states, "dataset_mse": mse / 2}}
        return {"model": model, "seed": seed, "return_mean": ret, "episodes": 2, **fidelity}

    rows = [row("teacher", 0, 100.0), row("teacher", 1, 110.0)]
    rows += [row("S", 0, 90.0, 0.01, 250), row("S", 1, 120.0, 0.03, 200)]
    table = aggregate(rows, discrete=False)
    assert table[0]["return_mean"] == 105.0 and table[1]["return_ratio"] == 1.0
    # seed 0: 0.01 per step over 250 steps in 2 episodes = 1.25 per episode; seed 1: 3.0
    assert table[1]["mse"] == pytest.approx(0.02) and table[1]["mse_per_episode"] == pytest.approx(2.125)
    write_table(table, tmp_path, "table1", "tiny", discrete=False)
    assert "mse (own states, summed per episode)" in (tmp_path / "table1.md").read_text()
    assert "| 2.1250 |" in (tmp_path / "table1.md").read_text()


def test_protocol_collect_maps_to_exploration_type_and_epsilon():
    assert collect_exploration("deterministic") == {"exploration_type": ExplorationType.DETERMINISTIC, "epsilon": 0.0}
    assert collect_exploration("sample") == {"exploration_type": ExplorationType.RANDOM, "epsilon": 0.0}
    # Pong's epsilon-greedy teacher: greedy, with random actions at the epsilon
    assert collect_exploration(0.0495) == {"exploration_type": ExplorationType.DETERMINISTIC, "epsilon": 0.0495}
    with pytest.raises(ValueError, match="float epsilon"):
        collect_exploration("greedy")
    with pytest.raises(ValueError, match="DETERMINISTIC or RANDOM"):
        run_protocol("demo", [], seeds=1, episodes=1, out_dir=Path("unused"), exploration_type=ExplorationType.MEAN)


def test_model_spec_reads_the_older_final_projection_name():
    spec = ModelSpec.from_dict({"name": "PW-Net*", "kind": "pwnet_star", "slots": 1, "final_projection": True})
    assert spec == ModelSpec("PW-Net*", "pwnet_star", slots=1, final_push=True)


def test_jobs_cover_only_the_missing_seeds_and_pickle(tmp_path):
    spec = ModelSpec("Shared-PW-Net P8-S2 kmeans", "shared", 8, 2, config={"epochs": 1})
    done = seed_file(tmp_path, spec.name, 1)
    assert done == tmp_path / "runs" / "Shared-PW-Net_P8-S2_kmeans" / "seed1.json"  # the committed layout
    done.parent.mkdir(parents=True)
    done.write_text(json.dumps({"model": spec.name, "seed": 1, "episodes": 2, "eval_env": {}}))
    base = Job("demo", None, tmp_path / "data", 2, ExplorationType.DETERMINISTIC, 0.0, {})
    jobs, rows = plan_jobs(base, [spec], seeds=2, out_dir=tmp_path, batch_size=64)
    assert [r["seed"] for r in rows] == [1]
    assert [(j.spec and j.spec.name, j.seeds) for j in jobs] == [(None, (0, 1)), (spec.name, (0,))]
    assert jobs[1].spec.config == {"batch_size": 64, "epochs": 1}  # the protocol's batch, under the spec's own
    assert jobs[1].out_files == (seed_file(tmp_path, spec.name, 0),)
    assert pickle.loads(pickle.dumps(jobs[1])) == jobs[1]  # what a spawn Pool sends its workers
