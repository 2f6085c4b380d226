"""Checking a published output against its manifest, in the root or as a downloaded copy.

- `quick_problems`: the manifest's file list and sizes (one listing of the output folder, no reads): every
  top-level entry present with its byte and file counts. Every cache hit passes this first (executor.plan,
  and the runner when it finds an output another run published), and `sqs status` calls a failure `corrupt`.
- `deep_problems`: every file's SHA-256 against `files.sha256`, and no file missing or extra (`sqs verify
  --deep`). A copy downloaded from an object-store root gets this check before a stage reads it.

Each problem is one line naming the file and what is wrong with it.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow.fs as pafs

MANIFEST = "manifest.json"
CHECKSUMS = "files.sha256"  # every output file, in `sha256sum -c` format
CHUNK = 1 << 20


def listing(fs: pafs.FileSystem, folder: str) -> dict:
    """relative path -> size of every file under `folder` (one recursive listing)."""
    sel = pafs.FileSelector(folder, recursive=True, allow_not_found=True)
    base = folder.rstrip("/") + "/"
    return {i.path[len(base):]: i.size for i in fs.get_file_info(sel) if i.type == pafs.FileType.File}


def quick_problems(fs: pafs.FileSystem, folder: str, manifest: dict, files: dict | None = None) -> list[str]:
    """What is missing or of the wrong size in `folder` by the manifest's `outputs` entries."""
    files = listing(fs, folder) if files is None else files
    totals = {}
    for rel, size in files.items():
        if rel in (MANIFEST, CHECKSUMS):
            continue
        entry = totals.setdefault(rel.split("/", 1)[0], [0, 0])
        entry[0] += size
        entry[1] += 1
    problems = [] if CHECKSUMS in files or not manifest.get("outputs") else [f"{CHECKSUMS}: missing"]
    for entry in manifest.get("outputs", []):
        got = totals.get(entry["path"])
        if got is None:
            problems.append(f"{entry['path']}: missing")
        elif got[1] != entry["files"]:
            problems.append(f"{entry['path']}: {got[1]} files, the manifest lists {entry['files']}")
        elif got[0] != entry["bytes"]:
            problems.append(f"{entry['path']}: {got[0]} bytes, the manifest says {entry['bytes']}")
    if problems and CHECKSUMS in files:  # name the files: one more read, only when something is wrong
        listed = _checksums(fs, folder)
        problems += [f"{rel}: missing" for rel in sorted(set(listed) - set(files))]
        problems += [f"{rel}: not in {CHECKSUMS}" for rel in sorted(set(files) - set(listed) - {MANIFEST, CHECKSUMS})]
    return problems


def deep_problems(fs: pafs.FileSystem, folder: str, manifest: dict) -> list[str]:
    """`quick_problems`, then every file's checksum against `files.sha256` (missing and extra files too)."""
    files = listing(fs, folder)
    problems = quick_problems(fs, folder, manifest, files)
    if CHECKSUMS not in files:
        return problems
    expected = _checksums(fs, folder)
    for rel in sorted(set(expected) | set(files)):
        if rel in (MANIFEST, CHECKSUMS):
            continue
        if rel not in files:
            problems.append(f"{rel}: missing")
        elif rel not in expected:
            problems.append(f"{rel}: not in {CHECKSUMS}")
        elif _sha256(fs, f"{folder.rstrip('/')}/{rel}") != expected[rel]:
            problems.append(f"{rel}: checksum differs from {CHECKSUMS}")
    return list(dict.fromkeys(problems))  # a file both missing by size and by checksum is said once


def local_problems(folder: Path, manifest: dict) -> list[str]:
    """`deep_problems` of a local folder (a downloaded copy)."""
    return deep_problems(pafs.LocalFileSystem(), str(Path(folder).resolve()), manifest)


def _checksums(fs: pafs.FileSystem, folder: str) -> dict:
    """relative path -> SHA-256, from the folder's files.sha256."""
    with fs.open_input_stream(f"{folder.rstrip('/')}/{CHECKSUMS}") as f:
        return dict(reversed(line.split("  ", 1)) for line in f.read().decode().splitlines() if line)


def _sha256(fs: pafs.FileSystem, path: str) -> str:
    h = hashlib.sha256()
    with fs.open_input_stream(path) as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()
