"""The one way mcrl's figures are made and saved: matplotlib's object API (a ``Figure`` of its own, never pyplot's
global state or backend, so a notebook's backend is left as it is)."""

from __future__ import annotations

from pathlib import Path

from mcrl._core.files import made_folder, write_atomically

__all__ = ["DPI", "new_figure", "output_folder", "plain_text", "save_figure"]

DPI = 120


def new_figure(width: float, height: float):
    """A ``matplotlib.figure.Figure`` of ``width`` x ``height`` inches at :data:`DPI`, constrained layout."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=DPI, layout="constrained")


def plain_text(text) -> str:
    """``text`` drawn as written: matplotlib reads text between two ``$`` as TeX (a target named ``pay_$5_to_$10``
    stopped the report with a parse error), so every ``$`` of a user's string (a target, a file, an env id) is
    escaped."""
    return str(text).replace("$", r"\$")


def save_figure(fig, path: Path) -> Path:
    """``fig`` written as a PNG at ``path`` (white background), whole or not at all (a temporary file renamed over
    it: a process killed while drawing leaves no truncated figure); the path."""
    return write_atomically(Path(path), lambda f: fig.savefig(f, format="png", dpi=DPI, facecolor="white"))


def output_folder(out_dir) -> Path:
    """The figures' folder, made if needed (McrlInputError naming it when it cannot be)."""
    return made_folder(out_dir, "figure directory")
