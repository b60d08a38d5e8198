"""What the benchmark scripts share: their figures saved as JSON where ``--out`` says."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def save_json(doc: Any, out: str | Path) -> Path:
    """``doc`` as indented JSON at ``out`` (its folder made if missing); says where."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2))
    print(f"wrote {path}")
    return path
