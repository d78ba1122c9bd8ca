"""The speed scripts run (at tiny sizes, on the CPU): they are committed for GPU machines
and long runs, and must not rot while nobody has one at hand."""

from __future__ import annotations

import json
import sys

import gpu_speed
import pytest
import sizing
import step_floor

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
