"""The speed scripts run (at tiny sizes, on the CPU): they are committed for GPU machines
and long runs, and must not rot while nobody has one at hand."""

from __future__ import annotations

import json
import sys

import compile_speed
import explanation_quality
import gate_recheck
import gpu_speed
import pytest
import sizing
import step_floor
import teacher_matrix

from torchrl_protopool.training.compile import cpp_compiler


def test_gpu_speed_script_runs_and_writes_its_ratios(tmp_path):
    out = tmp_path / "gpu"
    results = gpu_speed.main(["--device", "cpu", "--quick", "--out", str(out), "--data", str(tmp_path / "data")])
    saved = json.loads((out / "gpu_speed.json").read_text())
    assert saved["device"] == "cpu" and (out / "gpu_speed.png").is_file()
    assert saved["plain_loop_epoch_s"]["ratio"] > 0 and [f["batch"] for f in results["forward"]] == [1, 256]


@pytest.mark.parametrize(
    "compiled", [False, pytest.param(True, marks=pytest.mark.skipif(cpp_compiler() is None, reason="no C++ compiler"))]
)
def test_step_floor_times_the_bare_step(tmp_path, monkeypatch, compiled):
    argv = ["step_floor", "--dims", "8", "--steps", "20", "--repeats", "2", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", argv + (["--compile"] if compiled else []))
    step_floor.main()
    saved = json.loads((tmp_path / ("step_floor_compiled.json" if compiled else "step_floor.json")).read_text())
    (row,) = saved["rows"]
    assert saved["compiled"] is compiled and row["dim"] == 8 and row["step_s"] > 0
    assert row["epoch_s"] == pytest.approx(row["step_s"] * 1_000_000 / 32)


def _row(teacher: str, seed: int, default: float, auto: float, size: tuple[int, int]) -> dict:
    facts = {"seconds": 1.0, "gate": None}
    return {
        "teacher": teacher,
        "seed": seed,
        "teacher_return": 100.0,
        "default": {"prototypes": 8, "slots": 2, "ratio": default, **facts},
        "auto": {"prototypes": size[0], "slots": size[1], "ratio": auto, "curve": [], **facts},
    }


def test_the_sizing_table_is_mean_se_over_seeds_with_the_smallest(tmp_path):
    rows = [_row("a", 0, 0.9, 1.0, (4, 2)), _row("a", 1, 0.7, 0.98, (8, 3)), _row("b", 0, 1.0, 1.0, (4, 2))]
    table = sizing.summarise(rows)
    a = table[0]
    assert a["teacher"] == "a" and a["seeds"] == 2
    assert a["default"]["ratio"][0] == pytest.approx(0.8) and a["default"]["ratio"][1] == pytest.approx(0.1)
    assert a["default"]["min_ratio"] == 0.7 and a["auto"]["sizes"] == ["P4-S2", "P8-S3"]
    assert table[1]["default"]["ratio"][1] is None  # one seed: no standard error
    sizing.write_outputs(table, rows, tmp_path)
    lines = (tmp_path / "sizing.md").read_text().splitlines()
    assert lines[2].startswith("| a | 2 | 100.0 ± 0.0 | P8-S2 | 0.800 ± 0.100 (0.700) | P4-S2, P8-S3 | 0.990 ± 0.010")
    assert (tmp_path / "sizing.png").is_file() and json.loads((tmp_path / "sizing.json").read_text())["rows"] == rows


def _student(ratio: float, offline: bool, closed: bool) -> dict:
    gate = {"metric": "accuracy", "student": 0.9, "reference": 0.95, "passed": offline}
    warned = [] if closed else ["LowFidelityWarning: in the env the student returned ..."]
    return {"prototypes": 8, "slots": 2, "seconds": 2.0, "ratio": ratio, "offline_gate": gate,
            "closed_loop_gate": {"passed": closed}, "warnings": ["UserWarning: clipped", *warned]}  # fmt: skip


def test_the_teacher_matrix_counts_what_each_criterion_misjudges(tmp_path):
    """A student below 0.9 that a gate passes, or above 0.95 that it flags, is a misjudgement."""
    facts = {"discrete": False, "actions": 17, "observation_shape": [348], "at_bound": 0.9, "clipped_labels": 0.0}
    rows = [
        {"teacher": "demo", "seed": 0, "teacher_return": 100.0, "facts": facts,
         "recipe": _student(0.5, True, False), "auto": _student(0.99, False, True)},
        {"teacher": "demo", "seed": 1, "teacher_return": 120.0, "facts": facts,
         "recipe": _student(0.92, False, False), "auto": _student(0.97, True, True)},
    ]  # fmt: skip
    m = teacher_matrix.misjudged(rows)
    assert m["offline"] == {"students": 4, "short": 1, "short_passed": 1, "fine": 2, "fine_flagged": 1}
    assert m["closed_loop"] == {"students": 4, "short": 1, "short_passed": 0, "fine": 2, "fine_flagged": 0}
    assert m["warned"] == m["closed_loop"]  # here only the closed-loop gate warned
    (entry,) = teacher_matrix.summarise(rows)
    assert entry["recipe"]["offline_flagged"] == 1 and entry["recipe"]["closed_loop_flagged"] == 2
    assert entry["auto"]["error_over_head"][0] == pytest.approx(2.0)  # (1 − 0.9) / (1 − 0.95)
    teacher_matrix.write_outputs([entry], rows, tmp_path)
    text = (tmp_path / "teacher_matrix.md").read_text()
    assert "| demo | 348 → 17-d (90% at a bound, 0% clipped) | 2 | 110.0 ± 10.0 |" in text
    assert "| offline | 4 | 1 | 1 | 2 | 1 |" in text and "| closed loop | 4 | 1 | 0 | 2 | 0 |" in text
    assert "sequential gate" not in text  # no student judged by it
    rows[1]["auto"]["closed_loop_gate"]["verdict"] = "within"
    assert teacher_matrix.misjudged(rows, teacher_matrix.sequential)["closed_loop"]["students"] == 1
    assert "| closed loop, sequential gate | 1 | 0 | 0 | 1 | 0 |" in teacher_matrix.markdown([entry], rows)
    assert entry["targets"] == {"recipe": "met", "auto": "met"} and "online" not in entry


def test_the_teacher_matrix_counts_online_rounds_toward_a_warned_teachers_target():
    """``auto`` short and warned: its target is met only if the online student reaches 0.95."""
    facts = {"discrete": True, "actions": 4, "observation_shape": [8]}
    row = {"teacher": "demo", "seed": 0, "teacher_return": 100.0, "facts": facts,
           "recipe": _student(0.95, True, True), "auto": _student(0.75, True, False)}  # fmt: skip
    assert teacher_matrix.targets([row]) == {"recipe": "met", "auto": "missed"}
    online = row | {"online": _student(0.97, True, True)}
    (entry,) = teacher_matrix.summarise([online])
    assert entry["targets"]["auto"] == "met online" and entry["online"]["seeds"] == 1
    assert teacher_matrix.misjudged([online])["closed_loop"]["students"] == 3
    assert "| 0.970 (1) | met / met online |" in teacher_matrix.markdown([entry], [online])
    short_recipe = row | {"recipe": _student(0.5, True, True)}  # below 0.9, never warned
    assert teacher_matrix.targets([short_recipe])["recipe"] == "missed"


def test_the_gate_recheck_counts_misjudgements_against_the_longer_measure(tmp_path):
    """A student the matrix's 10 episodes found fine but the longer measure finds short is a
    student the gate passed wrongly there, and the recheck says so; gone students are skipped."""
    judged = _student(0.99, True, True)
    judged["closed_loop_gate"]["verdict"] = "within"
    row = {"teacher": "demo", "seed": 1, "teacher_return": 100.0, "recipe": judged}
    assert gate_recheck.recheck(row, tmp_path, 5) is None  # no student.pt under tmp_path
    long = {"teacher": "demo", "seed": 1, "episodes": 100, "teacher_return": 100.0,
            "recipe": judged | {"ratio": 0.85, "matrix_ratio": 0.99, "below_teacher_worst": 7}}  # fmt: skip
    text = gate_recheck.markdown([long])
    assert "| demo | 1 | recipe | 0.850 (0.850) | 0.990 | 7 | 1 of 1 |" in text
    assert "| closed loop | the matrix's 10 episodes | 1 | 0 | 0 | 1 | 0 |" in text
    assert "| closed loop | 100 episodes | 1 | 1 | 1 | 0 | 0 |" in text


def test_the_compile_table_is_mean_se_per_mode_and_compares_fidelity():
    rows = [
        {"workload": "demo", "mode": mode, "seed": seed, "fit_s": fit + seed,
         "held_out": {"dataset_accuracy": 0.9 + 0.01 * seed}, "return_mean": 200.0 + seed}
        for seed in (0, 1) for mode, fit in (("eager", 60.0), ("cold", 80.0), ("warm", 40.0))
    ]  # fmt: skip
    rows += [{"workload": "pong-sized", "mode": mode, "seed": 0, "fit_s": 10.0} for mode in compile_speed.MODES]
    demo, pong = compile_speed.summarise(rows)
    assert demo["seeds"] == 2 and demo["metric"] == "dataset_accuracy"
    assert demo["warm_s"][0] == pytest.approx(40.5) and demo["cold_s"][1] == pytest.approx(0.5)
    assert demo["eager_dataset_accuracy"][0] == pytest.approx(0.905) and "metric" not in pong
    lines = compile_speed.markdown([demo, pong]).splitlines()
    assert lines[2] == (
        "| demo | 2 | 60.5 ± 0.5 | 80.5 ± 0.5 | 40.5 ± 0.5 | accuracy 0.9050 ± 0.0050 / 0.9050 ± 0.0050 "
        "| 200.5 ± 0.5 / 200.5 ± 0.5 |"
    )
    assert lines[3].endswith("| — | — |")


def _explained(seed: int, ratio: float, refitted: float | None) -> dict:
    edit = {"dropped": {"ratio": 0.5}, "refitted": None if refitted is None else {"ratio": refitted}}
    edit |= {"refitted_s": 4.0, "moved": {"ratio": refitted + 0.1}, "moved_s": 9.0} if refitted is not None else {}
    return {"teacher": "t", "model_name": "m", "seed": seed, "deletion": {"ratio": {"student": ratio}},
            "ablation": {"ablations": [{"drop_mean": 3.0}, {"drop_mean": 10.0 * (seed + 1)}]},
            "stability": {"top_unchanged": [0.96, 0.8]}, "compactness": {"prototypes_needed": {"0.9": 2 + seed}},
            "consistency_with_previous_seed": {"consistency": 0.75}, "edit": edit}  # fmt: skip


def test_the_explanation_table_is_mean_se_over_seeds_and_marks_what_was_not_refitted():
    (row,) = explanation_quality.summarise([_explained(0, 0.2, 0.9), _explained(1, 0.4, 0.7)])
    assert row["seeds"] == 2 and row["deletion_ratio"] == pytest.approx((0.3, 0.1))
    assert row["largest_drop"] == pytest.approx((15.0, 5.0)) and row["consistency"] == (0.75, None)  # seed 1 only
    assert row["refitted_ratio"] == pytest.approx((0.8, 0.1)) and row["reassigned_ratio"] is None
    assert row["moved_ratio"] == pytest.approx((0.9, 0.1)) and row["moved_s"] == (9.0, 0.0)
    (fixed,) = explanation_quality.summarise([_explained(0, 0.2, None)])
    assert fixed["refitted_ratio"] is None and fixed["refit_s"] is None
    line = explanation_quality.markdown([fixed]).splitlines()[2]
    assert line.endswith("| 0.500 | – (–) | – (–) | – (–) |")
