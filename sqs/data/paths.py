"""File names from tables and info files are untrusted: they must stay inside the data root."""

from __future__ import annotations

import os
from pathlib import Path

from sqs.data.sample import BadInput, BadInputError


def resolve_inside(root: str | Path, name: str, sample: str, field: str) -> str:
    """`root/name` as an absolute path, or a BadInputError if `name` is absolute or climbs out of `root`.

    The check is lexical (`..` components), not through symlinks: a data root made of symlinks into other
    disks is a normal set-up, a `../../etc/passwd` in a table is not.
    """
    root = os.path.abspath(root)
    if not name or Path(name).is_absolute():
        raise BadInputError(BadInput(sample, str(name), field, "file name is empty or absolute"))
    path = os.path.normpath(os.path.join(root, name))
    if os.path.commonpath([root, path]) != root:
        raise BadInputError(BadInput(sample, str(name), field, f"file name escapes the data root {root}"))
    return path
