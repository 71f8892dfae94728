"""Shared by the benchmarks: a measured figure (:class:`Row`) and the one table format.

Every benchmark module has ``rows(argv=None) -> list[Row]`` (its figures, measured now) and a
``main()`` that prints them; ``benchmarks/run.py`` runs them all and prints one table.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

# benchmarks run as scripts: make the repository root importable (tests.synthetic_faces)
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Row:
    """stage : what was measured (a stage or step); figure : the measure; value : the result as
    text, units included; target : the issue's target ('' when none)."""

    stage: str
    figure: str
    value: str
    target: str = ""


def print_table(rows: list[Row], title: str = "") -> None:
    """Print rows as an aligned plain-text table (stage, figure, value, target)."""
    header = Row("stage", "figure", "value", "target")
    widths = [max(len(getattr(r, f)) for r in [header, *rows]) for f in ("stage", "figure", "value")]
    if title:
        print(title)
    for r in [header, Row(*("-" * w for w in widths), "-" * 6), *rows]:
        print(f"{r.stage:<{widths[0]}}  {r.figure:<{widths[1]}}  {r.value:>{widths[2]}}  {r.target}".rstrip())
