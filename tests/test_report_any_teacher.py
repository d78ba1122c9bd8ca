"""The report serves any teacher: MuJoCo renders headless, a frameless dataset's prototypes are
shown by their features, figures stay readable at 17 actions and 64 prototypes, and the tests of
the explanations have their sections (checked in headless Chromium too)."""

from __future__ import annotations

import ctypes.util
import importlib.util
import json
import os
import re
import subprocess
import sys
import textwrap

import pytest
import torch
from browser import headless_chromium
from matplotlib.image import imread
from torchrl.envs import GymEnv

from torchrl_protopool import (
    DistillConfig,
    Distiller,
    PushSchedule,
    SharedPWNet,
    collect_teacher_dataset,
    explain_decisions,
    make_env,
    wrap_teacher,
    write_report,
)
from torchrl_protopool.cli import build_parser
from torchrl_protopool.envs import rendering
from torchrl_protopool.explain import plot_assignment, plot_timeline
from torchrl_protopool.explain.labels import env_observation_names
from torchrl_protopool.explain.report import ReportError
from torchrl_protopool.teachers import build_ppo_actor

HEADLESS = os.environ.get("DISPLAY") is None and os.environ.get("WAYLAND_DISPLAY") is None
#: the tests that render MuJoCo: gymnasium[mujoco], and a display or libEGL
needs_gl = pytest.mark.skipif(
    importlib.util.find_spec("mujoco") is None or (HEADLESS and ctypes.util.find_library("EGL") is None),
    reason="MuJoCo rendering needs gymnasium[mujoco] and a display or libEGL",
)
#: the page is about 1100 px wide; a figure far beyond it (or a screen's height many times) is unreadable
MAX_PX = (2000, 2700)

_HEADLESS_SCRIPT = textwrap.dedent(
    """
    import json, os
    from torchrl_protopool import make_env
    make_env("HalfCheetah-v5").rollout(2)  # MuJoCo imported first, as the report's plain env does
    rollout = make_env("HalfCheetah-v5", from_pixels=True).rollout(2)
    print(json.dumps({"gl": os.environ.get("MUJOCO_GL"), "pixels": list(rollout["pixels"].shape),
                      "observation": list(rollout["observation"].shape)}))
    """
)


@needs_gl
def test_mujoco_renders_headless_without_mujoco_gl():
    # a fresh process without MUJOCO_GL nor a display: the library itself must choose EGL
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run(
        [sys.executable, "-c", _HEADLESS_SCRIPT], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen["gl"] == "egl"
    assert seen["pixels"][0] == 2 and seen["pixels"][-1] == 3  # frames, and ...
    assert seen["observation"] == [2, 17]  # ... the state the policy acts on (pixels_only=False)


def test_headless_mujoco_without_egl_names_the_setting(monkeypatch):
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(rendering.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(rendering.RenderingError, match="MUJOCO_GL=egl") as err:
        make_env("HalfCheetah-v5", from_pixels=True)
    assert "\n" not in str(err.value)
    assert "MUJOCO_GL" not in os.environ
    monkeypatch.setenv("DISPLAY", ":0")  # a display: GLFW works, nothing is chosen for the user
    assert rendering.headless_mujoco_gl("HalfCheetah-v5") is None and "MUJOCO_GL" not in os.environ
    fatal = type("FatalError", (Exception,), {"__module__": "mujoco"})
    failure = rendering.opengl_failure("Hopper-v5", fatal("an OpenGL platform library has not been loaded"))
    assert failure is not None and "MUJOCO_GL=egl" in str(failure) and "\n" not in str(failure)
    assert rendering.opengl_failure("Hopper-v5", ValueError("OpenGL")) is None  # other errors pass through


@pytest.fixture(scope="module")
def humanoid_report(tmp_path_factory):
    """The user's case in small: a 17-action MuJoCo Humanoid actor (untrained, seeded), a
    dataset without frames, a P34-S3 student, and its report."""
    path = tmp_path_factory.mktemp("humanoid")
    torch.manual_seed(0)
    env = make_env("Humanoid-v5")
    teacher = wrap_teacher(build_ppo_actor(env, hidden=32), env=env)
    dataset = collect_teacher_dataset(make_env("Humanoid-v5"), teacher, 3, path / "data", seed=1, progress=False)
    student = SharedPWNet(teacher, 34, 3)
    cfg = DistillConfig(epochs=2, freeze_last=1, batch_size=32, push=PushSchedule(start=1))
    with pytest.warns(UserWarning):  # an untrained teacher's student is far from faithful: it says so
        Distiller(student, dataset, cfg, out_dir=path / "student", logger=None, progress=False).fit()
    with pytest.MonkeyPatch.context() as patch:  # the EGL choice stays in this fixture
        patch.delenv("MUJOCO_GL", raising=False)
        page = write_report(
            path / "report", student, dataset, lambda **kw: make_env("Humanoid-v5", **kw), teacher=teacher, steps=12
        )
    return page, student, teacher


def _table(page_html: str, table_id: str) -> list[list[str]]:
    """The cells of the table ``table_id``, per row (header first)."""
    body = re.search(f'<table id="{table_id}">(.*?)</table>', page_html, re.S)
    assert body is not None, f"no table {table_id}"
    return [re.findall(r"<t[hd]>(.*?)</t[hd]>", row) for row in re.findall(r"<tr>(.*?)</tr>", body.group(1))]


@needs_gl
def test_frameless_teacher_gets_no_empty_gallery_cell(humanoid_report):
    page, student, _ = humanoid_report
    m = student.head.num_prototypes
    record = json.loads((page.parent / "report.json").read_text())
    assert record["gallery"]["drawn"] == m  # every cell shows its prototype
    assert record["gallery"]["kinds"] == ["features"] * m  # by its features: the dataset has no frames
    html_text = page.read_text()
    rows = _table(html_text, "gallery")[1:]
    assert len(rows) == m and all(row[1] == "features" and "σ" in row[4] for row in rows)
    assert "frame_size" in re.search(r'<p id="gallery-note">(.*?)</p>', html_text).group(1)
    # names from the env: the actuators, and the joints' coordinates in the features
    names = record["action_names"]
    assert len(names) == 17 and names[0] == "abdomen_y" and "dim 0" not in html_text
    from_env = env_observation_names(make_env("Humanoid-v5"), 348)  # its joints' coordinates, then blocks
    shown = [re.sub(r" [+-][\d.]+σ$", "", f) for row in rows for f in row[4].split(", ")]
    assert set(shown) <= set(from_env) and not any(f.startswith("obs ") for f in shown), shown
    # each explained decision shows its prototype's bars where a frame would be
    assert all((page.parent / f"decision{i}_prototype.png").is_file() for i in range(2))


@needs_gl
def test_report_sections_of_the_explanation_tests_hold_numbers(humanoid_report):
    page, student, teacher = humanoid_report
    tests = json.loads((page.parent / "explanation_tests.json").read_text())
    m = student.head.num_prototypes
    assert tests["deletion"]["ks"][0] == 0 and tests["deletion"]["ks"][-1] == m
    assert isinstance(tests["deletion"]["ratio"]["student"], float) and tests["deletion"]["metric"] == "mse"
    assert all(0.0 <= f <= 1.0 for f in tests["stability"]["top_unchanged"])
    assert tests["compactness"]["teacher_parameters"] == sum(p.numel() for p in teacher.actor.parameters())
    assert tests["ablation"] is None  # off by default: M + 1 evaluations
    html_text = page.read_text()
    for table_id, rows in (("deletion", len(tests["deletion"]["ks"]) + 2), ("stability", 4), ("compactness", 10)):
        table = _table(html_text, table_id)
        assert len(table) == rows, (table_id, table)
        assert all(re.fullmatch(r"-?[\d.e+-]+( of \d+)?|–", cell) for row in table[1:] for cell in row[1:]), table
    assert 'id="ablation-off"' in html_text and (page.parent / "deletion.png").is_file()
    ratio = re.search(r'<b id="deletion-ratio">(.*?)</b>', html_text).group(1)
    assert float(ratio) == pytest.approx(tests["deletion"]["ratio"]["student"], rel=1e-3)


def _px(path) -> tuple[int, int]:
    height, width = imread(path).shape[:2]
    return width, height


@needs_gl
def test_figures_for_17_actions_and_64_prototypes_have_a_readable_size(humanoid_report, tmp_path):
    page, _, teacher = humanoid_report
    for name in ("assignment", "gallery", "timeline", "deletion"):
        width, height = _px(page.parent / f"{name}.png")
        assert 300 <= width <= MAX_PX[0] and 200 <= height <= MAX_PX[1], (name, width, height)
    big = SharedPWNet(teacher, 64, 3)  # untrained: its assignment is its logits' argmax
    matrix = plot_assignment(big, tmp_path / "assignment", usage=torch.rand(64).tolist())
    assert matrix.shape == (17, 64, 3) and torch.equal(matrix.sum((1, 2)), torch.full((17,), 3.0))
    width, height = _px(tmp_path / "assignment.png")
    assert width <= 1300 and height <= MAX_PX[1], (width, height)  # one panel per action: 6000 px wide
    rollout = make_env("Humanoid-v5").rollout(10, big)
    plot_timeline(explain_decisions(big, rollout), tmp_path / "timeline")
    width, height = _px(tmp_path / "timeline.png")
    assert width <= MAX_PX[0] and 300 <= height <= 1200, (width, height)


def test_ablation_section_and_flag(tmp_path):
    """A 1-d continuous teacher (Pendulum: its renderer needs no OpenGL) without frames, with
    the in-env ablation on; and the CLI flag that turns it on."""
    torch.manual_seed(0)
    factory = lambda **kw: make_env("Pendulum-v1", max_episode_steps=40, **kw)  # noqa: E731
    env = factory()
    teacher = wrap_teacher(build_ppo_actor(env, hidden=16), env=env)
    dataset = collect_teacher_dataset(factory(), teacher, 2, tmp_path / "data", seed=1, progress=False)
    student = SharedPWNet(teacher, 4, 1)
    cfg = DistillConfig(epochs=2, freeze_last=1, batch_size=32, push=PushSchedule(start=1))
    Distiller(student, dataset, cfg, out_dir=tmp_path / "student", logger=None, progress=False).fit()
    page = write_report(tmp_path / "report", student, dataset, factory, steps=10, decisions=1, ablation_episodes=2)
    tests = json.loads((page.parent / "explanation_tests.json").read_text())
    assert [a["prototype"] for a in tests["ablation"]["ablations"]] == [0, 1, 2, 3]
    assert len(tests["ablation"]["baseline"]["returns"]) == 2
    rows = _table(page.read_text(), "ablation")
    assert [row[0] for row in rows[1:]] == ["p0", "p1", "p2", "p3"] and (page.parent / "ablation.png").is_file()
    assert "cos θ" in page.read_text()  # Pendulum's documented features name the bars
    pixels_only = lambda **kw: GymEnv("Pendulum-v1", from_pixels=True)  # noqa: E731  (torchrl's default: pixels only)
    with pytest.raises(ReportError, match="pixels_only=False"):
        write_report(tmp_path / "refused", student, dataset, pixels_only, steps=5)
    assert build_parser().parse_args(["explain", "runs/x", "--ablation-episodes", "3"]).ablation_episodes == 3
    assert build_parser().parse_args(["explain", "runs/x"]).ablation_episodes == 0


@needs_gl
def test_frameless_report_renders_in_headless_chromium(humanoid_report, tmp_path):
    page, student, _ = humanoid_report
    driver = headless_chromium(1200, 2400)
    try:
        driver.get(page.resolve().as_uri())
        images = driver.execute_script(
            "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth]);"
        )
        assert all(done and width > 0 for _, done, width in images), images
        assert {"gallery.png", "deletion.png", "decision0_prototype.png"} <= {src for src, _, _ in images}
        rows = driver.execute_script(
            "return ['gallery', 'deletion', 'stability', 'compactness']"
            ".map(id => document.getElementById(id) ? document.getElementById(id).rows.length : 0);"
        )
        assert rows[0] == student.head.num_prototypes + 1 and rows[2:] == [4, 10] and rows[1] > 3, rows
        heading = driver.execute_script("return document.getElementById('explanation-tests').textContent;")
        ratio = driver.execute_script("return document.getElementById('deletion-ratio').textContent;")
        assert heading == "Do the explanations hold?" and float(ratio) > 0
        shot = tmp_path / "report.png"
        assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    finally:
        driver.quit()
