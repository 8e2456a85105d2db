"""What the benchmark scripts print and keep: a JSON summary on stdout and, with ``--out``, the same in a file."""

from __future__ import annotations

import json
from pathlib import Path


def write_report(out: dict, path: Path | None) -> None:
    """Prints ``out`` as indented JSON and writes it to ``path`` (its folder made) unless ``path`` is None."""
    text = json.dumps(out, indent=1)
    print(text)
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
