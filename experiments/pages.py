"""The result sections of the ``docs/experiments`` pages, rendered from the stored results.

Each page is prose written by hand (the protocol decided before the run, the commands, what the
result means) down to the line :data:`MARKER`; everything after it is rewritten from the stored
results: the runs of ``experiments/long_results.json`` named in :data:`PAGES`, and for
``estimator_vs_networks.md`` the table of ``experiments/estimator_vs_networks_results.json``.

``python -m experiments.pages`` rewrites them; ``--check`` only reports the pages whose results
section differs from the stored results (exit 1), which ``tests/test_docs.py`` asserts never
happens.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from experiments.long import REPO, _load, markdown

DOCS = REPO / "docs" / "experiments"
MARKER = "<!-- results below: written by python -m experiments.pages -->"
PAGES: dict[str, tuple[str, ...]] = {
    "calqnet_cpu.md": ("synthetic_long", "synthetic300_long"),
    "odometry.md": ("odometry_synthetic", "odometry_synthetic_dof", "odometry_synthetic_large"),
    "three_labels.md": ("experiment_labels",),
    "training_geometry.md": ("experiment_geometry",),
    "networks.md": ("experiment_archs",),
}
ESTIMATOR_PAGE = "estimator_vs_networks.md"


def results_lines(page: str, runs: dict[str, Any] | None = None) -> list[str]:
    """The markdown that follows :data:`MARKER` on ``page``."""
    if page == ESTIMATOR_PAGE:
        from experiments.estimator_vs_networks import RESULTS

        stored: list[str] = json.loads(RESULTS.read_text()).get("markdown", [])
        return stored
    runs = runs if runs is not None else _load()["runs"]
    return markdown({name: runs[name] for name in PAGES[page]})


def rendered(path: Path, runs: dict[str, Any] | None = None) -> str:
    """``path``'s text with its results section rewritten; a page without the marker is an
    error (its prose would be lost)."""
    text = path.read_text()
    if MARKER not in text:
        raise ValueError(f"{path}: no results marker {MARKER!r}")
    head = text.split(MARKER, 1)[0]
    body = "\n".join(results_lines(path.name, runs)).strip("\n")
    return f"{head}{MARKER}\n\n{body}\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.pages", description=__doc__)
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if stale")
    args = ap.parse_args(argv)
    runs = _load()["runs"]
    stale = []
    for page in (*PAGES, ESTIMATOR_PAGE):
        path = DOCS / page
        text = rendered(path, runs)
        if text == path.read_text():
            continue
        stale.append(page)
        if not args.check:
            path.write_text(text)
    for page in stale:
        print(f"docs/experiments/{page}: {'stale' if args.check else 'rewritten'}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
