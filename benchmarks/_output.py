"""What the benchmark scripts share: their figures saved as JSON where ``--out`` says."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def min_median(times: list[float]) -> dict[str, float]:
    """The minimum and median of alternated timings (the minimum is the figure on a noisy
    machine), rounded to 3 decimals."""
    return {"min": round(min(times), 3), "median": round(float(np.median(times)), 3)}


def side_by_side(
    times: dict[bool, list[float]], on: str, off: str, digits: int = 3
) -> tuple[dict[str, dict[str, float]], float]:
    """Alternated timings with a feature on (``True``) and off, as :func:`min_median` under
    the labels ``on`` and ``off``, and the ratio of their minima (on / off) to ``digits``."""
    labelled = {(on if key else off): min_median(v) for key, v in times.items()}
    return labelled, round(min(times[True]) / min(times[False]), digits)


def save_json(doc: Any, out: str | Path) -> Path:
    """``doc`` as indented JSON at ``out`` (its folder made if missing); says where."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2))
    print(f"wrote {path}")
    return path
