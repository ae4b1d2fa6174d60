"""Regenerate the figures of docs/tutorial.md and docs/reproductions.md into docs/img/ (about two minutes).

    .venv/bin/python docs/make_figures.py

Every figure comes from the command shown beside it on the page (the same commands, run here through
``mcrl.cli.main``); the PNGs are then shrunk (at most 1100 pixels wide, 128-colour palette) so the repository stays
small.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from PIL import Image

IMG = Path(__file__).resolve().parent / "img"
MAX_WIDTH = 1100

TUTORIAL = [
    (["predict", "Blackjack-v1", "--policy", "stick20", "--episodes", "500000", "--plot", "{tmp}/predict"],
     {"predict/blackjack_values.png": "tutorial_prediction.png"}),
    (["control", "Blackjack-v1", "--method", "es", "--episodes", "5000000", "--plot", "{tmp}/control"],
     {"control/blackjack_policy.png": "tutorial_control.png"}),
    (["simulate", "Blackjack-v1", "--behavior", "uniform", "--episodes", "100000", "--out", "{tmp}/logs.parquet"], {}),
    (["evaluate", "{tmp}/logs.parquet", "--target", "stick20", "--compare", "stick17", "--report", "{tmp}/report"],
     {"report/weights.png": "tutorial_weights.png", "report/estimates.png": "tutorial_estimates.png"}),
]
REPRODUCTIONS = {"fig5_1.png": "fig5_1.png", "fig5_2.png": "fig5_2.png", "fig5_3.png": "fig5_3.png",
                 "fig5_4.png": "fig5_4.png", "racetrack_a_off_policy.png": "racetrack_a_off_policy.png",
                 "racetrack_b_off_policy.png": "racetrack_b_off_policy.png",
                 "racetrack_learning.png": "racetrack_learning.png"}


def run(args: list[str]) -> None:
    from mcrl.cli._app import main

    print("mcrl", " ".join(args), flush=True)
    try:
        main(args)
    except SystemExit as exit_request:
        if exit_request.code not in (0, None):
            sys.exit(f"mcrl {' '.join(args)} failed with status {exit_request.code}")


def shrunk(source: Path, target: Path) -> None:
    image = Image.open(source).convert("RGB")
    if image.width > MAX_WIDTH:
        image = image.resize((MAX_WIDTH, round(image.height * MAX_WIDTH / image.width)), Image.LANCZOS)
    image.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(target, optimize=True)
    print(f"  {target.relative_to(IMG.parent)}: {target.stat().st_size // 1024} KiB")


def main() -> None:
    IMG.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        for args, figures in TUTORIAL:
            run([a.format(tmp=tmp) for a in args])
            for source, name in figures.items():
                shrunk(tmp / source, IMG / name)
        run(["reproduce", "all", "--out", str(tmp / "reproduce")])
        for source, name in REPRODUCTIONS.items():
            shrunk(tmp / "reproduce" / source, IMG / name)


if __name__ == "__main__":
    main()
