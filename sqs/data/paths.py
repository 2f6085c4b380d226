"""File names from tables and info files are untrusted: they must stay inside the data root."""

from __future__ import annotations

from pathlib import Path

from sqs.data.sample import BadInput, BadInputError


def resolve_inside(root: str | Path, name: str, sample: str, field: str) -> str:
    """`root/name` as an absolute path, or a BadInputError if `name` is absolute or climbs out of `root`."""
    root = Path(root).resolve()
    if not name or Path(name).is_absolute():
        raise BadInputError(BadInput(sample, str(name), field, "file name is empty or absolute"))
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise BadInputError(BadInput(sample, str(name), field, f"file name escapes the data root {root}"))
    return str(path)
