"""Explanations: attributions add up, figures show the learned assignment, metrics are
consistent, and the HTML report renders in a real headless browser."""

from __future__ import annotations

import json

import pytest
import torch
from browser import headless_chromium
from matplotlib.image import imread

from torchrl_protopool import (
    BCMLP,
    DistillConfig,
    Distiller,
    PushSchedule,
    SharedPWNet,
    collect_teacher_dataset,
    explain_decisions,
    interpretability_metrics,
    keys,
    make_env,
    write_report,
)
from torchrl_protopool.cli import main as cli
from torchrl_protopool.explain import (
    explanation_to_dict,
    plot_assignment,
    plot_gallery,
    plot_online_rounds,
    plot_timeline,
)
from torchrl_protopool.explain.report import ACTION_NAMES


@pytest.fixture(scope="module")
def framed_run(teacher, tmp_path_factory):
    """One bundled-teacher episode with rendered frames, and a briefly distilled student."""
    path = tmp_path_factory.mktemp("explain")
    env = make_env("LunarLander-v3", from_pixels=True)
    dataset = collect_teacher_dataset(env, teacher, 1, path / "data", frame_size=(60, 90), seed=2, progress=False)
    student = SharedPWNet(teacher, 6, 2)
    cfg = DistillConfig(epochs=5, freeze_last=1, batch_size=32, push=PushSchedule(start=1))
    Distiller(student, dataset, cfg, out_dir=path / "student", logger=None, progress=False).fit()
    return path, student, dataset


def test_explanation_adds_up_and_points_to_real_states(framed_run, teacher):
    _, student, dataset = framed_run
    rollout = make_env("LunarLander-v3").rollout(30, student)
    expl = explain_decisions(student, rollout, dataset, top=2)
    states = expl["states"]
    # logits are W · slot similarities: the contributions sum to the output, per slot and per prototype
    torch.testing.assert_close(states["contribution"].sum(-1), states["output"])
    torch.testing.assert_close(states["prototype_contribution"].sum(-1), states["output"])
    assert torch.equal(states["decision"], states["action"].argmax(-1))
    best = states["prototype_contribution"].abs().argmax(-1).gather(1, states["decision"].unsqueeze(1))[:, 0]
    assert torch.equal(states["decision_prototypes"][:, 0], best)
    protos = expl["prototypes"]
    head = student.head
    assert torch.equal(protos["dataset_index"], head.prototype_index)
    assert torch.equal(protos["frame"], dataset.all_rows[keys.FRAME][head.prototype_index].as_subclass(torch.Tensor))
    assert torch.equal(
        protos["step"], dataset.all_rows[keys.STEP][head.prototype_index].reshape(-1).as_subclass(torch.Tensor)
    )
    assert torch.equal(expl["slots", "prototype"], head.assigned_prototypes())
    one = explain_decisions(student, make_env("LunarLander-v3").reset())
    assert one["states"].batch_size == torch.Size([]) and one["states", "decision_prototypes"].shape == (3,)
    exported = json.loads(json.dumps(explanation_to_dict(expl)))
    assert len(exported["states"]["decision"]) == 30 and "frame" not in exported["prototypes"]
    with pytest.raises(TypeError, match="no prototypes"):
        explain_decisions(BCMLP(teacher), rollout)


def test_figures_show_what_the_model_holds(framed_run, tmp_path):
    _, student, dataset = framed_run
    matrix = plot_assignment(student, tmp_path / "assignment", ACTION_NAMES["demo"])
    held = student.head.assignment_logits.argmax(1)  # [N, K]: the learned assignment's argmax
    expected = torch.nn.functional.one_hot(held, student.head.num_prototypes).transpose(1, 2).float()
    assert torch.equal(matrix, expected)
    assert (tmp_path / "assignment.png").stat().st_size > 0 and (tmp_path / "assignment.svg").exists()
    expl = explain_decisions(student, make_env("LunarLander-v3").rollout(20, student), dataset)
    assert plot_gallery(expl, tmp_path / "gallery") == student.head.num_prototypes  # one real frame each
    dominant = plot_timeline(expl, tmp_path / "timeline")
    assert torch.equal(dominant, expl["states", "decision_prototypes"][:, 0])


def test_online_rounds_plot_writes_a_png(tmp_path):
    # a round without a standard error (one episode: None, or NaN from a JSON round trip) draws no bar
    rounds = [
        {"round": 0, "return_mean": -120.0, "return_se": 15.0},
        {"round": 1, "return_mean": 40.0, "return_se": None},
        {"round": 2, "return_mean": 180.0, "return_se": float("nan")},
    ]
    path = tmp_path / "online.png"
    plot_online_rounds(rounds, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = imread(path)
    assert image.shape[:2] == (330, 550)  # the 5 × 3 in figure at 110 dpi


def test_interpretability_metrics_are_consistent(framed_run):
    _, student, dataset = framed_run
    m = interpretability_metrics(student, dataset, purity_k=10)
    usage = torch.tensor(m["usage"])
    assert usage.sum().item() == pytest.approx(1.0) and m["dead"] == [i for i, u in enumerate(m["usage"]) if u == 0]
    held = student.head.assigned_prototypes()
    assert m["sharing"] == [int((held == p).any(-1).sum()) for p in range(student.head.num_prototypes)]
    assert all(p is None or 0.0 <= p <= 1.0 for p in m["purity"])
    assert all((p is None) == (s == 0) for p, s in zip(m["purity"], m["sharing"], strict=True))
    assert 0.0 <= m["sharpness"] <= 1.0 and len(m["slot_orthogonality"]) == student.head.num_actions


def _browser():
    return headless_chromium(1200, 2400)


def test_report_renders_in_headless_chromium(framed_run, tmp_path):
    _, student, dataset = framed_run
    run_metrics = {"student": {"return_mean": 10.0, "return_se": 1.0, "episodes": 2, "fidelity": {"accuracy": 0.9}}}
    page = write_report(
        tmp_path / "report",
        student,
        dataset,
        lambda **kw: make_env("LunarLander-v3", **kw),
        run_metrics=run_metrics,
        action_names=ACTION_NAMES["demo"],
        steps=60,
        decisions=3,
    )
    driver = _browser()
    try:
        driver.get(page.resolve().as_uri())
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth]);"
        )
        assert len(images) >= 5  # assignment, gallery, timeline, video, decisions
        assert all(done and width > 0 for _, done, width in images), images
        assert {"assignment.png", "gallery.png", "timeline.png", "episode.gif"} <= {src for src, _, _ in images}
        rows = driver.execute_script(
            "return ['run-table', 'metrics', 'orthogonality', 'decisions']"
            ".map(id => document.getElementById(id) ? document.getElementById(id).rows.length : 0);"
        )
        assert rows == [2, student.head.num_prototypes + 1, student.head.num_actions + 1, 4], rows
        shot = tmp_path / "report.png"
        assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    finally:
        driver.quit()


def test_cli_explain_writes_the_report_of_a_run_folder(framed_run, tmp_path, capsys):
    path, student, _ = framed_run
    student.save(path / "student" / "student.pt")
    (path / "run.json").write_text(json.dumps({"teacher": "demo", "student": "student/student.pt", "data": "data"}))
    cli(["explain", str(path), "--out", str(tmp_path / "r"), "--steps", "40"])
    assert (tmp_path / "r" / "index.html").exists() and "report:" in capsys.readouterr().out
    assert json.loads((tmp_path / "r" / "interpretability.json").read_text())["purity_k"] == 50
