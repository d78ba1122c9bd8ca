"""The speed scripts run (at tiny sizes, on the CPU): they are committed for GPU machines
and long runs, and must not rot while nobody has one at hand."""

from __future__ import annotations

import json

import gpu_speed


def test_gpu_speed_script_runs_and_writes_its_ratios(tmp_path):
    out = tmp_path / "gpu"
    results = gpu_speed.main(["--device", "cpu", "--quick", "--out", str(out), "--data", str(tmp_path / "data")])
    saved = json.loads((out / "gpu_speed.json").read_text())
    assert saved["device"] == "cpu" and (out / "gpu_speed.png").is_file()
    assert saved["plain_loop_epoch_s"]["ratio"] > 0 and [f["batch"] for f in results["forward"]] == [1, 256]
