"""Checking a published output against its manifest, in the root or as a downloaded copy.

- `quick_problems`: the manifest's file list and sizes (one listing of the output folder, no reads): every
  top-level entry present with its byte and file counts. Every cache hit passes this first (executor.plan,
  and the runner when it finds an output another run published), and `sqs status` calls a failure `corrupt`.
- `deep_problems`: every file's SHA-256 against `files.sha256`, no file missing or extra, and `files.sha256`
  itself against the manifest's `outputs[].sha256` (a file altered and its line rewritten to match is still
  found) (`sqs verify --deep`). A copy downloaded from an object-store root gets this check before a stage reads
  it.
- `parse_manifest`: a manifest.json that is empty, half-written, not an object or without the fields these
  checks read raises `ManifestUnreadable` naming the file; `sqs status` and `sqs verify` call that output
  corrupt and `sqs run` recomputes it.

Each problem is one line naming the file and what is wrong with it.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pyarrow.fs as pafs

MANIFEST = "manifest.json"
CHECKSUMS = "files.sha256"  # every output file, in `sha256sum -c` format
CHUNK = 1 << 20
CHECKSUM_LINE = re.compile(r"([0-9a-f]{64})  (.+)")  # as write_checksums writes it (`sha256sum` format)


class ManifestUnreadable(ValueError):
    """A manifest.json that is no manifest: its output is corrupt (reported by status and verify, recomputed by
    run), not a reason to stop."""

    def __init__(self, path: str, why: str):
        self.path, self.why = path, why
        super().__init__(f"manifest unreadable: {path} ({why})")


def parse_manifest(data: bytes, path: str) -> dict:
    """The manifest in `data` (the bytes of `path`); ManifestUnreadable naming `path` when it is none."""
    try:
        manifest = json.loads(data)
    except ValueError:  # UnicodeDecodeError included
        raise ManifestUnreadable(path, "empty" if not data.strip() else "not JSON (half-written?)") from None
    why = _shape_problem(manifest)
    if why:
        raise ManifestUnreadable(path, why)
    return manifest


def _shape_problem(manifest) -> str:
    """What makes `manifest` unusable by the cache, status and verify ("" when nothing)."""
    if not isinstance(manifest, dict):
        return f"a JSON {type(manifest).__name__}, not an object"
    for name in ("stage", "key", "build"):
        if not isinstance(manifest.get(name), str):
            return f"{name!r} is not a string"
    timings = manifest.get("timings")
    if not isinstance(timings, dict) or not _number(timings.get("seconds")):
        return "'timings.seconds' is not a number"
    outputs = manifest.get("outputs")
    if not isinstance(outputs, list):
        return "'outputs' is not a list"
    for i, entry in enumerate(outputs):
        fields = isinstance(entry, dict) and isinstance(entry.get("path"), str) and isinstance(entry.get("sha256"), str)
        if not fields or not all(_count(entry.get(k)) for k in ("bytes", "files")):
            return f"outputs[{i}] is not {{path, bytes, files, sha256}}"
    return ""


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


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
        lines, broken = checksum_lines(fs, folder)
        listed = {rel for _, rel in lines}
        problems += broken
        problems += [f"{rel}: missing" for rel in sorted(listed - set(files))]
        problems += [f"{rel}: not in {CHECKSUMS}" for rel in sorted(set(files) - listed - {MANIFEST, CHECKSUMS})]
    return problems


def deep_problems(fs: pafs.FileSystem, folder: str, manifest: dict) -> list[str]:
    """`quick_problems`, then every file's checksum against `files.sha256` (missing and extra files too), and
    `files.sha256` against the manifest."""
    files = listing(fs, folder)
    problems = quick_problems(fs, folder, manifest, files)
    if CHECKSUMS not in files:
        return problems
    lines, broken = checksum_lines(fs, folder)
    problems += broken + against_manifest(lines, manifest)
    expected = {rel: digest for digest, rel in lines}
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


def against_manifest(lines: list[tuple[str, str]], manifest: dict) -> list[str]:
    """Where `files.sha256` disagrees with the manifest's `outputs[].sha256` (as write_checksums made them: a
    top-level file's own SHA-256, a folder's SHA-256 of its lines in file order). Without this, a file altered
    after publishing, with its line in `files.sha256` rewritten to match, would pass."""
    digests = {}
    for digest, rel in lines:
        top = rel.split("/", 1)[0]
        if rel == top:
            digests[top] = digest
        else:
            digests.setdefault(top, hashlib.sha256()).update(f"{digest}  {rel}\n".encode())
    problems = []
    for entry in manifest.get("outputs", []):
        got = digests.get(entry["path"])
        if got is None:  # no line at all: said as missing or not listed
            continue
        if isinstance(got, str) and got != entry["sha256"]:
            problems.append(f"{entry['path']}: checksum in {CHECKSUMS} differs from the manifest's")
        elif not isinstance(got, str) and got.hexdigest() != entry["sha256"]:
            problems.append(f"{entry['path']}: its files' lines in {CHECKSUMS} differ from the manifest's checksum")
    return problems


def local_problems(folder: Path, manifest: dict) -> list[str]:
    """`deep_problems` of a local folder (a downloaded copy)."""
    return deep_problems(pafs.LocalFileSystem(), str(Path(folder).resolve()), manifest)


def checksum_lines(fs: pafs.FileSystem, folder: str) -> tuple[list[tuple[str, str]], list[str]]:
    """(SHA-256, relative path) per line of the folder's files.sha256, in file order, and one problem per line
    that is not `<64 hex digits>  <path>`, named by its line number."""
    with fs.open_input_stream(f"{folder.rstrip('/')}/{CHECKSUMS}") as f:
        text = f.read().decode("utf-8", errors="replace")
    lines, broken = [], []
    for number, line in enumerate(text.split("\n"), 1):  # "\n" only: a path may hold any other character
        match = CHECKSUM_LINE.fullmatch(line)
        if match:
            lines.append((match[1], match[2]))
        elif line:
            broken.append(f"{CHECKSUMS} line {number}: expected '<sha256>  <path>', got {line[:80]!r}")
    return lines, broken


def _sha256(fs: pafs.FileSystem, path: str) -> str:
    h = hashlib.sha256()
    with fs.open_input_stream(path) as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()
