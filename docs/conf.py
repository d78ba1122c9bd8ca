"""Sphinx configuration of the torchrl-protopool documentation.

Build it with ``sphinx-build -W -b html docs docs/_build/html`` (``pip install -e ".[docs]"``
first). The build imports the package (API reference, command-line reference) and executes
the tutorials under ``tutorials/`` with sphinx-gallery; ``-D plot_gallery=0`` skips running
them for a quick look at the rest of the site.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(DOCS / "_ext"))
sys.path.insert(0, str(ROOT))

import torchrl_protopool  # noqa: E402

project = "torchrl-protopool"
author = "the torchrl-protopool authors"
copyright = "torchrl-protopool authors"
release = torchrl_protopool.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "myst_parser",
    "sphinxarg.ext",
    "sphinx_gallery.gen_gallery",
    "protopool_docs",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
templates_path = ["_templates"]
# design.md, benchmarks.md, scaling.md and explanations.md are read on GitHub as they are and
# included by the pages under guide/, which add what only the site has (figures, generated tables)
exclude_patterns = [
    "_build",
    "design.md",
    "benchmarks.md",
    "scaling.md",
    "explanations.md",
    "generated/tutorials/*.ipynb",
    "generated/tutorials/*.py",
    "generated/tutorials/*.zip",
    "generated/tutorials/*.md5",
    "generated/tutorials/*.json",
]

# -- autodoc / napoleon (Google-style docstrings) -----------------------------------------------
autosummary_generate = True
autosummary_imported_members = True
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_class_signature = "mixed"
autodoc_preserve_defaults = True
autodoc_inherit_docstrings = False  # torch.nn.Module's long docstrings are not this library's
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_attr_annotations = True
add_module_names = False
python_display_short_literal_types = True

# -- Markdown ------------------------------------------------------------------------------------
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# -- tutorials: executed scripts (sphinx-gallery) ------------------------------------------------
sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "tutorials"),
    "gallery_dirs": "generated/tutorials",
    "filename_pattern": r"tutorial_\w+\.py$",  # execute every tutorial
    "ignore_pattern": r"__init__\.py",
    "within_subsection_order": "FileNameSortKey",
    "download_all_examples": False,
    "remove_config_comments": True,
    "image_scrapers": ("matplotlib",),
    "reset_modules": ("matplotlib",),
    "abort_on_example_error": True,
    "show_memory": False,
    "show_signature": False,
    "write_computation_times": True,
    "capture_repr": ("_repr_html_", "__repr__"),
    "min_reported_time": 1,
}

# -- HTML ----------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"torchrl-protopool {release}"
html_static_path = ["_static"]
html_css_files = ["protopool.css"]
html_show_sourcelink = False
html_copy_source = False
html_theme_options = {"navigation_with_keys": True}

# no inventories can be fetched where these docs build (no network): references to torch,
# tensordict and torchrl objects become plain links to their documentation's search page
# (protopool_docs.external_link), and the build never tries to download anything
os.environ.setdefault("MPLBACKEND", "Agg")


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """A warning a tutorial triggers reads on its page as the user sees it, without the path
    of the library file that raised it."""
    return f"{category.__name__}: {message}\n"


warnings.formatwarning = _format_warning
