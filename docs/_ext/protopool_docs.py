"""The documentation's local Sphinx extension.

- **API pages from ``__all__``**: one page per layer of the library, written before
  autosummary runs, listing every public name of the layer (so a new public name shows up
  without anyone editing the docs). A name the top level re-exports is documented once, as
  ``torchrl_protopool.<name>``, and linked from its layer's page.
- **Result tables from the committed JSON**: a Markdown table preceded by a
  ``<!-- results-table ... -->`` comment is rendered from the benchmark scripts' JSON
  (``benchmarks/results/*/table1.json`` ...): every measured cell comes from the JSON, and a
  cell of the hand-written table that disagrees with it is a build warning (an error under
  ``-W``), so the Markdown read on GitHub cannot drift from the results either.
  ``<!-- results-md: FILE -->`` does the same with a Markdown file a script wrote.
- **Plain links for torch, tensordict and torchrl**: their inventories cannot be fetched
  offline, so references to their objects link to the search page of their documentation.
"""

from __future__ import annotations

import importlib
import inspect
import json
import re
from dataclasses import dataclass
from pathlib import Path

from docutils import nodes
from sphinx.application import Sphinx
from sphinx.util import logging

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]

# -- plain links to the documentation of the libraries the package builds on ----------------------

EXTERNAL_SEARCH = {
    "torch": "https://docs.pytorch.org/docs/stable/search.html?q=",
    "tensordict": "https://docs.pytorch.org/tensordict/stable/search.html?q=",
    "torchrl": "https://docs.pytorch.org/rl/stable/search.html?q=",
    "gymnasium": "https://gymnasium.farama.org/search.html?q=",
}


def external_link(app: Sphinx, env, node, contnode):
    """``missing-reference``: a torch / tensordict / torchrl / gymnasium object becomes a link
    to its documentation's search page (the public name: its last component)."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    base = EXTERNAL_SEARCH.get(target.split(".")[0])
    if base is None:
        return None
    ref = nodes.reference("", "", internal=False, refuri=base + target.rsplit(".", 1)[-1], reftitle=target)
    ref.append(contnode)
    return ref


# -- docstrings as the library writes them -------------------------------------------------------

#: ``|x|`` is an absolute value in the library's docstrings, never a reST substitution
ABSOLUTE = re.compile(r"(?<![\\|`])\|([^|\s`][^|`]*?)\|(?![|_`])")


def plain_docstrings(app: Sphinx, what: str, name: str, obj, options, lines: list[str]) -> None:
    """``autodoc-process-docstring``: ``|x|`` (outside literals) stays as written, and a
    constant without a doc comment of its own does not show its type's docstring (``dict``'s)."""
    type_doc = " ".join((type(obj).__doc__ or "").split())
    if what in ("data", "attribute") and type_doc and " ".join(" ".join(lines).split()) == type_doc:
        lines.clear()
        return
    for i, line in enumerate(lines):
        parts = line.split("``")
        parts[::2] = [ABSOLUTE.sub(r"\\|\1\\|", part) for part in parts[::2]]
        lines[i] = "``".join(parts)


def init_signature(app: Sphinx, what: str, name: str, obj, options, signature, return_annotation):
    """``autodoc-process-signature``: a TensorDict module's class shows its ``__init__``'s
    parameters, not the ``(*args, **kwargs)`` of the ``__new__`` its base class defines."""
    if what != "class" or not signature or "*args" not in signature:
        return None
    try:
        params = list(inspect.signature(obj.__init__).parameters.values())[1:]
    except (TypeError, ValueError):
        return None
    plain = [p.replace(annotation=inspect.Parameter.empty) for p in params]
    return str(inspect.Signature(plain)), return_annotation


# -- API pages, one per layer ---------------------------------------------------------------------


@dataclass(frozen=True)
class Layer:
    page: str
    module: str
    title: str
    intro: str


#: the API reference's pages, one per layer of ``docs/design.md``'s table (which ``tests/test_layers.py`` checks)
LAYERS = (
    Layer(
        "toplevel",
        "torchrl_protopool",
        "torchrl_protopool",
        "",  # the package's docstring says it
    ),
    Layer(
        "modules",
        "torchrl_protopool.modules",
        "torchrl_protopool.modules",
        "Policies: the teacher wrapper, the prototype head, Shared-PW-Net and its baselines.",
    ),
    Layer(
        "objectives",
        "torchrl_protopool.objectives",
        "torchrl_protopool.objectives",
        "The distillation objective, a TorchRL ``LossModule``.",
    ),
    Layer(
        "data",
        "torchrl_protopool.data",
        "torchrl_protopool.data",
        "Teacher datasets: replay buffers on disk, collection.",
    ),
    Layer(
        "training",
        "torchrl_protopool.training",
        "torchrl_protopool.training",
        "The distillation loops, prototype initialisation and push, schedules.",
    ),
    Layer(
        "evaluation",
        "torchrl_protopool.evaluation",
        "torchrl_protopool.evaluation",
        "Students against their teacher: return and fidelity.",
    ),
    Layer(
        "explain",
        "torchrl_protopool.explain",
        "torchrl_protopool.explain",
        "Explanations, figures, interpretability metrics and the HTML report.",
    ),
    Layer(
        "workflows",
        "torchrl_protopool.workflows",
        "torchrl_protopool.workflows",
        "The distillation workflow the commands and the demo share.",
    ),
    Layer(
        "demo",
        "torchrl_protopool.demo",
        "torchrl_protopool.demo",
        "The demo: the bundled teacher distilled, evaluated and explained in one call.",
    ),
    Layer(
        "teachers",
        "torchrl_protopool.teachers",
        "torchrl_protopool.teachers",
        "The bundled teachers, third-party loaders and PPO teacher training.",
    ),
    Layer("envs", "torchrl_protopool.envs", "torchrl_protopool.envs", "Environment factories."),
    Layer("keys", "torchrl_protopool.keys", "torchrl_protopool.keys", "Every tensordict key the library uses."),
    Layer("checkpoint", "torchrl_protopool.checkpoint", "torchrl_protopool.checkpoint", "The checkpoint format."),
    Layer(
        "utilities",
        "",
        "Utilities",
        "Seeded randomness, ``torch.distributed`` helpers and the run folders the commands share.",
    ),
)
UTILITY_MODULES = ("torchrl_protopool.seeding", "torchrl_protopool.distributed", "torchrl_protopool.runs")
#: modules documented inline (their names are constants with ``#:`` comments), not one page per name
INLINE = ("torchrl_protopool.keys", "torchrl_protopool.checkpoint")


def public_names(module: str) -> list[str]:
    return list(importlib.import_module(module).__all__)


def sections(module: str) -> list[tuple[str, list[str]]]:
    """``__all__`` in the groups its source's comments give it (``# its dataset``), if any."""
    source = Path(importlib.import_module(module).__file__).read_text()
    block = re.search(r"^__all__ = \[(.*?)^\]", source, re.S | re.M)
    groups: list[tuple[str, list[str]]] = [("", [])]
    for line in block[1].splitlines() if block else []:
        comment = re.match(r"\s*#\s*(.+)", line)
        if comment:
            groups.append((comment[1].strip(), []))
        groups[-1][1].extend(re.findall(r"[\"']([A-Za-z_][\w]*)[\"']", line.split("#")[0]))
    groups = [(title, names) for title, names in groups if names]
    listed = [n for _, names in groups for n in names]
    return groups if sorted(listed) == sorted(public_names(module)) else [("", public_names(module))]


def _is_module(module: str, name: str) -> bool:
    return type(getattr(importlib.import_module(module), name)).__name__ == "module"


def _is_callable(module: str, name: str) -> bool:
    obj = getattr(importlib.import_module(module), name)
    return callable(obj) and not isinstance(obj, dict)


def documented_as(name: str, module: str) -> str:
    """Where a public name is documented: at the top level when it is re-exported there."""
    top = importlib.import_module("torchrl_protopool")
    obj = getattr(importlib.import_module(module), name)
    if module != "torchrl_protopool" and name in top.__all__ and getattr(top, name) is obj:
        return f"torchrl_protopool.{name}"
    return f"{module}.{name}"


def _summary(module: str, names: list[str]) -> list[str]:
    callables = [n for n in names if _is_callable(module, n)]
    constants = [n for n in names if not _is_callable(module, n) and not _is_module(module, n)]
    lines: list[str] = []
    if callables:
        lines += [f".. currentmodule:: {module}", "", ".. autosummary::", "   :toctree: generated"]
        lines += ["   :nosignatures:", ""]
        lines += [f"   {n}" for n in callables] + [""]
    if constants:
        lines += ["Constants", "~~~~~~~~~", ""]
        for n in constants:
            lines += [f".. autodata:: {module}.{n}", "   :no-value:", ""]
    return lines


def layer_page(layer: Layer) -> str:
    title = layer.title
    lines = [f".. _api-{layer.page}:", "", title, "=" * len(title), ""] + ([layer.intro, ""] if layer.intro else [])
    if layer.module in INLINE:
        # one entry per name, in ``__all__``'s order (automodule would skip undocumented constants)
        lines += [f".. automodule:: {layer.module}", "   :no-members:", ""]
        for name in public_names(layer.module):
            obj = getattr(importlib.import_module(layer.module), name)
            if isinstance(obj, type):
                lines += [f".. autoclass:: {layer.module}.{name}", "   :members:", ""]
            elif callable(obj):
                lines += [f".. autofunction:: {layer.module}.{name}", ""]
            else:
                lines += [f".. autodata:: {layer.module}.{name}", ""]
        return "\n".join(lines) + "\n"
    modules = UTILITY_MODULES if not layer.module else (layer.module,)
    for module in modules:
        names = public_names(module)
        if not layer.module:
            lines += [module, "-" * len(module), "", f".. automodule:: {module}", "   :no-members:", ""]
        elif module != "torchrl_protopool":
            lines += [f".. automodule:: {module}", "   :no-members:", ""]
        if module == "torchrl_protopool":
            lines += [".. automodule:: torchrl_protopool", "   :no-members:", ""]
            for title, group in sections(module):
                heading = title[:1].upper() + title[1:]
                lines += [heading, "-" * len(heading), ""] if title else []
                subs = [n for n in group if _is_module(module, n)]
                lines += [f"``{n}``: see :ref:`api-{n}`." for n in subs] + [""]
                lines += _summary(module, [n for n in group if n not in subs])
            continue
        reexported = [n for n in names if documented_as(n, module) != f"{module}.{n}"]
        own = [n for n in names if n not in reexported]
        if reexported:
            links = ", ".join(f":obj:`~torchrl_protopool.{n}`" for n in reexported)
            lines += [f"Also in this layer, documented at the top level (:ref:`api-toplevel`): {links}.", ""]
        lines += _summary(module, own)
    return "\n".join(lines) + "\n"


def tutorial_images_optional(app: Sphinx, config) -> None:
    """``-D plot_gallery=0`` skips running the tutorials: the pages that show their figures
    then build without them instead of failing under ``-W``."""
    if str(config.plot_gallery).lower() in ("0", "false", "no", "off"):
        config.suppress_warnings = [*config.suppress_warnings, "image.not_readable"]


def write_api_pages(app: Sphinx, config=None) -> None:
    """``config-inited`` (before Sphinx looks for documents and autosummary writes its stubs):
    write ``reference/api/<layer>.rst``."""
    out = Path(app.srcdir) / "reference" / "api"
    out.mkdir(parents=True, exist_ok=True)
    for layer in LAYERS:
        text = layer_page(layer)
        path = out / f"{layer.page}.rst"
        if not path.is_file() or path.read_text() != text:  # unchanged pages are not rebuilt
            path.write_text(text)


# -- result tables from the committed JSON --------------------------------------------------------

MARKER = re.compile(r"^<!--\s*results-(?P<kind>table|md)\b(?P<spec>.*?)-->[ \t]*\n", re.S | re.M)
MINUS = "\u2212"


def _cells(line: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def _plain(cell: str) -> str:
    return " ".join(cell.replace("**", "").replace("-", MINUS).split())


def _number(x: float, fmt: str) -> str:
    return format(x, fmt).replace("-", MINUS)


def format_field(row: dict | None, field: str) -> str:
    """One measured cell, as the benchmark pages write it."""
    if row is None:
        return "–"
    if field == "return":
        se = row.get("return_se")
        return _number(row["return_mean"], ".2f") + (f" ± {se:.2f}" if se is not None else "")
    if field == "agreement":
        if "accuracy" in row:
            return f"accuracy {100 * row['accuracy']:.2f}%"
        return f"MSE {row['mse']:.4f}" if "mse" in row else "–"
    key = "return_ratio" if field == "ratio" else field
    if row.get(key) is None:
        return "–"
    value = row[key]
    if field == "ratio":
        return _number(value, ".3f")
    if "accuracy" in field:
        return f"{100 * value:.2f}%"
    if field == "mse_per_episode":
        return _number(value, ".3f")
    return _number(value, ".4f")


def _label(cell: str) -> str:
    """A row's model name as the JSON writes it: without the cell's emphasis, ``kmeans``."""
    cell = cell.strip()
    if cell.startswith("**") and cell.endswith("**") and len(cell) > 4:
        cell = cell[2:-2]
    return cell.replace("k-means", "kmeans").strip()


def _match(rows: list[dict], label: str) -> dict | None:
    label = _label(label)
    for row in rows:
        model = row["model"]
        if model == label or model.endswith(" " + label):
            return row
        if model == "teacher" and label.startswith("teacher"):
            return row
    return None


def _parse_spec(spec: str) -> tuple[dict[str, Path], list[str], list[str] | None]:
    sources: dict[str, Path] = {}
    columns: list[str] = []
    rows: list[str] | None = None
    for raw in spec.strip().splitlines():
        key, _, value = raw.strip().partition(":")
        if not value:
            if key:
                sources["source"] = ROOT / key.strip()
            continue
        key, value = key.strip(), value.strip()
        if key == "columns":
            columns = [c.strip() for c in value.split("|")]
        elif key == "rows":
            rows = [r.strip() for r in value.split("|")]
        else:
            sources[key] = ROOT / value
    return sources, columns, rows


def _where(docname: str, lineno: int) -> str:
    return f"{docname}:{lineno}"


def render_table(spec: str, table: list[str], where: str) -> list[str]:
    """The hand-written ``table`` with every measured cell taken from the JSON of ``spec``."""
    sources, columns, rows = _parse_spec(spec)
    data = {}
    for alias, path in sources.items():
        if not path.is_file():
            logger.warning(f"{where}: results-table source {path.relative_to(ROOT)} does not exist")
            return table
        data[alias] = json.loads(path.read_text())
    default = next(iter(data))
    header, rule, body = table[0], table[1], table[2:]
    if len(columns) != len(_cells(header)):
        logger.warning(f"{where}: results-table names {len(columns)} columns, the table has {len(_cells(header))}")
        return table
    out = [header, rule]
    for i, line in enumerate(body):
        cells = _cells(line)
        label_at = columns.index("model") if "model" in columns else None
        if rows is not None:
            model, _, alias = rows[i].partition("@")
            source = data.get(alias or default, [])
        else:
            model, source = (cells[label_at] if label_at is not None else ""), data[default]
        new = list(cells)
        for j, column in enumerate(columns):
            if column in ("-", "model"):
                continue
            alias, _, field = column.rpartition(".")
            rows_of = source if rows is not None and not alias else data.get(alias or default, [])
            json_row = _match(rows_of, model)
            if json_row is None:
                logger.warning(f"{where}: no row {model!r} in the JSON of results-table column {column!r}")
                continue
            value = format_field(json_row, field)
            if _plain(cells[j]) != _plain(value):
                logger.warning(
                    f"{where}: row {model!r}, column {column!r}: the page says {cells[j]!r}, "
                    f"the results say {value!r} (update the Markdown from the JSON)"
                )
                new[j] = value
        out.append("| " + " | ".join(new) + " |")
    paths = ", ".join(f"<code>{p.relative_to(ROOT)}</code>" for p in sources.values())
    return [*out, "", f"<p class='results-source'>Values from {paths}.</p>"]


def render_md(spec: str, tables: list[str], where: str) -> list[str]:
    path = ROOT / spec.strip().lstrip(":").strip()
    if not path.is_file():
        logger.warning(f"{where}: results-md source {spec.strip()} does not exist")
        return tables
    generated = [line for line in path.read_text().splitlines() if not line.startswith("# ")]
    while generated and not generated[0].strip():
        generated.pop(0)
    if [_plain(x) for x in generated if x.strip()] != [_plain(x) for x in tables if x.strip()]:
        logger.warning(f"{where}: the tables differ from {path.relative_to(ROOT)} (update the Markdown from it)")
    return [*generated, "", f"<p class='results-source'>Values from <code>{path.relative_to(ROOT)}</code>.</p>"]


def render_results(text: str, docname: str) -> str:
    """Replace every marked table of a Markdown text by its rendering from the results."""
    out: list[str] = []
    pos = 0
    for mark in MARKER.finditer(text):
        out.append(text[pos : mark.start()])
        lineno = text.count("\n", 0, mark.start()) + 1
        rest = text[mark.end() :].split("\n")
        taken: list[str] = []
        for line in rest:
            is_table = line.startswith("|")
            if is_table or (mark["kind"] == "md" and not line.strip() and taken):
                taken.append(line)
            else:
                break
            if mark["kind"] == "table" and not is_table:
                break
        while taken and not taken[-1].strip():
            taken.pop()
        where = _where(docname, lineno)
        if not taken:
            logger.warning(f"{where}: a results-{mark['kind']} comment must be followed by a Markdown table")
            new = []
        elif mark["kind"] == "table":
            new = render_table(mark["spec"], taken, where)
        else:
            new = render_md(mark["spec"], taken, where)
        consumed = len("\n".join(taken))
        out.append("\n".join(new))
        pos = mark.end() + consumed
    out.append(text[pos:])
    return "".join(out)


def on_include_read(app: Sphinx, relative_path: Path, parent_docname: str, content: list[str]) -> None:
    if str(relative_path).endswith(".md") and "results-" in content[0]:
        content[0] = render_results(content[0], str(relative_path))


def on_source_read(app: Sphinx, docname: str, source: list[str]) -> None:
    if "<!-- results-" in source[0]:
        source[0] = render_results(source[0], docname)


def setup(app: Sphinx) -> dict:
    app.connect("config-inited", write_api_pages)
    app.connect("config-inited", tutorial_images_optional)
    app.connect("missing-reference", external_link)
    app.connect("autodoc-process-docstring", plain_docstrings)
    app.connect("autodoc-process-signature", init_signature)
    app.connect("include-read", on_include_read)
    app.connect("source-read", on_source_read)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
