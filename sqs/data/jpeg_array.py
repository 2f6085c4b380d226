"""JPEG files in a zarr array: zero-padded bytes in one (R, N, L) uint8 array, and their (R, N) lengths.

Zarr v3 has no specified variable-length bytes type (zarr-python's own is marked unstable), so each row of N
camera files is one chunk of L bytes, L the longest file of the array, with the padding left to the chunk's
compressor (zstd at level 1 stores the JPEG bytes as raw blocks and the zeros as almost nothing). A length of 0
marks a file that is absent (a frame whose source could not be read).
"""

from __future__ import annotations

import numpy as np


def pack(rows: list[list[bytes | None]]) -> tuple[np.ndarray, np.ndarray]:
    """R rows of N files (None = absent) -> ((R, N, L) uint8 zero-padded bytes, (R, N) int32 lengths)."""
    n = max((len(r) for r in rows), default=0)
    if any(len(r) != n for r in rows):
        raise ValueError("every row needs the same number of files")
    lengths = np.array([[len(b) if b else 0 for b in r] for r in rows], dtype=np.int32).reshape(len(rows), n)
    data = np.zeros((len(rows), n, max(1, int(lengths.max(initial=0)))), dtype=np.uint8)
    for i, r in enumerate(rows):
        for j, b in enumerate(r):
            if b:
                data[i, j, :len(b)] = np.frombuffer(b, dtype=np.uint8)
    return data, lengths


def unpack(row: np.ndarray, lengths: np.ndarray) -> list[bytes | None]:
    """One row: (N, L) uint8 and (N,) lengths -> N files' bytes, None where absent."""
    return [row[j, :int(k)].tobytes() if k > 0 else None for j, k in enumerate(lengths)]
