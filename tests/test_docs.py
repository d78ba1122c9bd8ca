"""The documentation: the README's and the quickstart's code runs, the site builds with
warnings as errors (its tutorials executed), every internal link of the built site
resolves, every public name has its page, and the pages render in headless Chromium."""

from __future__ import annotations

import html.parser
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path
from unittest import mock
from urllib.parse import unquote, urlsplit

import pytest
from browser import headless_chromium

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

# -- the README's code ------------------------------------------------------------------------------

#: the full settings of the README's snippets → small ones; each must still be in the README
SMALL_SETTINGS = {
    "episodes=30": "episodes=2",
    "DistillConfig(epochs=40, freeze_last=10)": "DistillConfig(epochs=2, freeze_last=1)",
    "DistillConfig()": "DistillConfig(epochs=2, freeze_last=1)",
    "OnlineConfig(rounds=5)": "OnlineConfig(rounds=1, frames_per_round=100, eval_episodes=1)",
    "env.rollout(300, student)": "env.rollout(50, student)",
}


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), re.S | re.M)


def small(code: str) -> str:
    for full, reduced in SMALL_SETTINGS.items():
        code = code.replace(full, reduced)
    return code


def test_readme_settings_are_those_the_test_shrinks():
    readme = "\n".join(python_blocks(ROOT / "README.md"))
    assert readme, "README.md has no ```python block"
    missing = [full for full in SMALL_SETTINGS if full not in readme]
    assert not missing, f"README.md no longer says {missing}: update SMALL_SETTINGS in this test"


@pytest.mark.parametrize("page", ["README.md", "docs/quickstart.md"])
def test_python_blocks_run(page, tmp_path, monkeypatch, capsys):
    """The ``python`` blocks of a page run in order, in one namespace (as a reader pastes
    them), in a fresh working directory, with small settings."""
    blocks = python_blocks(ROOT / page)
    assert blocks
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    for i, code in enumerate(blocks):
        exec(compile(small(code), f"{page} block {i + 1}", "exec"), namespace)
    assert (tmp_path / "runs").is_dir()  # the snippets wrote their runs where the reader is
    assert "accuracy" in capsys.readouterr().out  # the student's fidelity was printed


# -- generated tables -------------------------------------------------------------------------------


def _ext():
    sys.path.insert(0, str(DOCS / "_ext"))
    try:
        return importlib.import_module("protopool_docs")
    finally:
        sys.path.remove(str(DOCS / "_ext"))


def test_benchmark_tables_are_rendered_from_the_results():
    ext = _ext()
    text = (DOCS / "benchmarks.md").read_text()
    assert text.count("<!-- results-table") >= 9
    with mock.patch.object(ext.logger, "warning") as warn:
        page = ext.render_results(text, "benchmarks.md")
    assert not warn.called, warn.call_args_list  # the Markdown agrees with the committed JSON
    assert page.count("class='results-source'") == text.count("<!-- results-")
    assert "<!-- results-" not in page
    # a cell retyped wrong is a warning (an error under -W), and the page shows the JSON's value
    wrong = text.replace("| PW-Net | 11.50 ± 1.27 |", "| PW-Net | 11.50 ± 1.29 |", 1)
    assert wrong != text
    with mock.patch.object(ext.logger, "warning") as warn:
        page = ext.render_results(wrong, "benchmarks.md")
    assert warn.call_count == 1 and "11.50 ± 1.29" in warn.call_args[0][0]
    assert "| PW-Net | 11.50 ± 1.27 |" in page


# -- the built site ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """``sphinx-build -W`` into a temporary folder, the tutorials executed again."""
    out = tmp_path_factory.mktemp("docs")
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-q"]
    cmd += ["-D", "sphinx_gallery_conf.run_stale_examples=True", "-d", str(out / "doctrees")]
    cmd += [str(DOCS), str(out / "html")]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, timeout=1800)
    assert proc.returncode == 0, f"sphinx-build failed:\n{proc.stdout[-5000:]}\n{proc.stderr[-15000:]}"
    return out / "html"


class _Links(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for key in ("id", "name"):
            if attrs.get(key):
                self.ids.add(attrs[key])
        for key in ("href", "src"):
            if attrs.get(key) and not (tag == "a" and key == "src"):
                self.links.append(attrs[key])


def _parse(path: Path) -> _Links:
    parser = _Links()
    parser.feed(path.read_text(errors="replace"))
    return parser


def test_every_internal_link_resolves(site):
    pages = {p: _parse(p) for p in site.rglob("*.html")}
    broken = []
    for page, parsed in pages.items():
        for link in parsed.links:
            url = urlsplit(link)
            if url.scheme or link.startswith(("//", "mailto:", "javascript:", "data:")):
                continue
            target = (page.parent / unquote(url.path)).resolve() if url.path else page
            if target.is_dir():
                target = target / "index.html"
            if not target.is_file():
                broken.append(f"{page.relative_to(site)}: {link} (no file)")
            elif url.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if unquote(url.fragment) not in ids:
                    broken.append(f"{page.relative_to(site)}: {link} (no anchor)")
    assert not broken, "\n".join(broken[:50])
    assert len(pages) > 50


def test_every_public_name_is_documented(site):
    ext = _ext()
    ids = set().union(*(_parse(p).ids for p in (site / "reference").rglob("*.html")))
    modules = [layer.module for layer in ext.LAYERS if layer.module] + list(ext.UTILITY_MODULES)
    missing = []
    for module in modules:
        for name in ext.public_names(module):
            if ext._is_module(module, name):
                continue
            where = ext.documented_as(name, module)
            if where not in ids:
                missing.append(where)
    assert not missing, missing
    # the command line reference is generated from the parser: every sub-command is there
    from torchrl_protopool.cli import build_parser

    sections = _parse(site / "reference" / "cli.html").ids
    commands = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction").choices
    assert {f"protopool-{name}" for name in commands} <= sections, list(commands)


def _browser():
    return headless_chromium(1300, 1500)


def test_pages_render_in_headless_chromium(site, tmp_path_factory):
    pages = {
        "index": site / "index.html",
        "api": site / "reference" / "api" / "generated" / "torchrl_protopool.SharedPWNet.html",
        "tutorial": site / "generated" / "tutorials" / "tutorial_1_distil_and_explain.html",
        "explanations": site / "guide" / "explanations.html",
    }
    shots = tmp_path_factory.mktemp("screenshots")
    driver = _browser()
    try:
        for name, page in pages.items():
            driver.get(page.as_uri())
            images = driver.execute_script(
                "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth]);"
            )
            assert all(done and width > 0 for _, done, width in images), (name, images)
            if name != "api":
                assert images, f"the {name} page shows no image"
            title = driver.execute_script("return document.querySelector('article h1').textContent;")
            assert title.strip(), name
            if name == "api":
                assert "SharedPWNet" in title
                assert driver.execute_script("return document.querySelectorAll('dl.py.class').length;") >= 1
            if name in ("index", "api"):
                shot = shots / f"{name}.png"
                assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
                print(f"screenshot of the {name} page: {shot}")
    finally:
        driver.quit()


def test_the_design_pages_hook_example_runs(teacher, dataset, tmp_path, monkeypatch):
    """docs/design.md's user hook, run as written (fewer epochs): it logs its metric every epoch."""
    (code,) = [block for block in python_blocks(DOCS / "design.md") if "register_op" in block]
    assert "DistillConfig(epochs=30)" in code
    code = code.replace("DistillConfig(epochs=30)", "DistillConfig(epochs=3, freeze_last=1)")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"teacher": teacher, "dataset": dataset}
    exec(compile(code, "docs/design.md", "exec"), namespace)
    assert namespace["distiller"].epoch == 3 and (tmp_path / "runs" / "hooked" / "student.pt").is_file()
    (logged,) = (tmp_path / "runs" / "hooked" / "logs").rglob("*distinct_prototype_states*")
    assert len(logged.read_text().strip().splitlines()) == 3  # one row per epoch
