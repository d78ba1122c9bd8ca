"""What the student-vs-teacher sweeps (``sizing.py``, ``teacher_matrix.py``, ``many_dims.py``,
``explanation_quality.py``) print alike: mean ± SE cells and ratio bar charts."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def pm(pair: tuple[float, float | None] | None, digits: int = 3) -> str:
    """``mean ± se`` (``mean`` alone for one seed; ``–`` for nothing)."""
    if pair is None:
        return "–"
    mean, se = pair
    return f"{mean:.{digits}f}" + (f" ± {se:.{digits}f}" if se is not None else "")


def ratio_bars(
    labels: list[str], series: dict[str, list[tuple[float, float | None]]], path: Path, line: float, **style
) -> None:
    """One group of bars per label, one bar per series (mean with its SE), a dashed line at
    ``line`` × the teacher; ``style``: ``figsize``, ``fontsize``, ``rotation``, ``ylabel``."""
    fig, ax = plt.subplots(figsize=style.get("figsize", (7.0, 3.4)))
    width = 0.76 / len(series)
    for k, (name, pairs) in enumerate(series.items()):
        x = [i + (k - (len(series) - 1) / 2) * width for i in range(len(labels))]
        ax.bar(x, [p[0] for p in pairs], width, yerr=[p[1] or 0.0 for p in pairs], capsize=3, label=name)
    ax.axhline(line, color="k", lw=0.8, ls="--", label=f"{line} × teacher")
    rotation = style.get("rotation", 0)
    ax.set_xticks(range(len(labels)), labels, fontsize=style.get("fontsize", 8), rotation=rotation,
                  ha="right" if rotation else "center")  # fmt: skip
    ax.set_ylabel(style.get("ylabel", "student / teacher return"), fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
