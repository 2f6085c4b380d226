"""Files read from a dataset are untrusted: only regular files are read, each under a size cap of its kind.

A name in a table may be a symlink to `/dev/zero` (read until memory runs out), a FIFO (an `open` that blocks for
ever, waiting for a writer), or a 10 GB sparse file (allocated whole by a bare `read()`). So every reader here
checks the file before opening it, opens it with `O_NONBLOCK` (a FIFO swapped in after the check then opens at
once instead of blocking) and checks the opened file again, refuses a size over its cap from the metadata, and
reads at most cap + 1 bytes (a file that grows while read is still bounded).

Every refusal is a ValueError whose message says what the file is and why (FileNotFoundError stays itself):
ingest quarantines the sample with it, and a table's refusal names the table.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

MiB = 1 << 20
# The caps, per kind. A nuScenes camera JPEG is ~0.2 MB; a JPEG of the largest decoded size (images.MAX_SIDE
# squared) at high quality stays under 64 MiB.
MAX_IMAGE_BYTES = 64 * MiB
# JSON tables and info files are read whole into memory, and parsed JSON takes several times its bytes: the cap
# keeps that below a machine's memory while staying far above nuScenes' largest table.
MAX_TABLE_BYTES = 2048 * MiB
# SurroundOcc occupancy: at most one (x, y, z, label) int64 row per voxel of the 200 x 200 x 16 grid is 20 MB.
MAX_OCCUPANCY_BYTES = 32 * MiB

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def special(mode: int) -> str:
    """What a non-regular file is ("a FIFO", "a character device", ...); "" for a regular file."""
    if stat.S_ISREG(mode):
        return ""
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def check_regular(path: str | Path, what: str = "file") -> os.stat_result:
    """The stat of `path` (through symlinks); ValueError unless it is a regular file."""
    st = os.stat(path)
    kind = special(st.st_mode)
    if kind:
        raise ValueError(f"{what} is {kind}, not a regular file")
    return st


def open_regular(path: str | Path, what: str = "file"):
    """`path` opened for binary reading, checked to be a regular file before and after opening (see the module)."""
    check_regular(path, what)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        kind = special(os.fstat(fd).st_mode)
        if kind:  # swapped after the check
            raise ValueError(f"{what} is {kind}, not a regular file")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_capped(path: str | Path, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of the regular file `path`; ValueError when it is not one or holds more than `max_bytes`."""
    with open_regular(path, what) as f:
        size = os.fstat(f.fileno()).st_size
        if size > max_bytes:  # refused before anything is allocated: a sparse file costs nothing to make
            raise ValueError(f"{what} is {size} bytes, over the {max_bytes}-byte limit")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{what} is over the {max_bytes}-byte limit (it grew while read)")
    return data


def read_image(path: str | Path) -> bytes:
    """A camera image file's bytes (see `read_capped`)."""
    return read_capped(path, MAX_IMAGE_BYTES, "camera image")
