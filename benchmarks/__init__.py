"""The benchmark scripts (each runs as ``python benchmarks/NAME.py``) and what their commands share."""

from __future__ import annotations

from pathlib import Path


def write_record(out: str | Path, record: dict) -> int:
    """Write a benchmark's ``record`` to the JSON file ``out`` (atomically), say so; the exit status 0."""
    from jaxmobman._util import write_json

    out = Path(out)
    write_json(out, record)
    print(f"wrote {out}")
    return 0
