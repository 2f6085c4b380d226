"""The content-keyed stage cache: keys, manifests, and publishing stage outputs into a run root.

A stage's output lives at `<root>/<stage>/<key>/`. The key hashes what determines the output: the stage's name
and kind, its resolved parameters, its variant, its inputs' keys, the dataset card and the fingerprint of its
data, the fingerprint of the code the stage function runs (fingerprint.py), and KEY_VERSION. The folder is
complete exactly when its `manifest.json` exists, so the manifest is written last; it is a cache hit when its
files pass the manifest's list and sizes (verify.py) and its inputs' build ids are those of the inputs' current
outputs (a recomputed input makes it stale even under the same key).

Every computation gets a build id (a uuid, `build` in the manifest); the manifest records its inputs' keys
(`inputs`) and build ids (`input_builds`), its code and data fingerprints (`code`, `data`) and its parameters,
so `sqs status` can say why an older output of a stage no longer fits.

The root is a local path or a URI (`s3://`, `gs://`, `hdfs://`, `file://` through pyarrow; any other fsspec
protocol through pyarrow's fsspec handler). Stages never see the root directly: they write into a local folder
and read their inputs from local folders, and the Store moves outputs between those folders and the root.

- Local root: a stage writes into `<root>/<stage>/.tmp-<key>-<random>/` (the same filesystem, so nothing is
  copied) and the folder, manifest included, is renamed into place in one step.
- Remote root: a stage writes into the local scratch folder (`$SQS_SCRATCH` as the driver sees it, default
  `<tmp>/sqs-scratch`; the Store carries it to every task), the files are uploaded to `<root>/<stage>/<key>/`,
  and `manifest.json` is uploaded last. Object stores have no atomic folder rename; a half-uploaded folder has
  no manifest, is a cache miss, and is replaced on the next run. Inputs are downloaded once per machine into
  `<scratch>/inputs/<stage>/<key>/` and reused while their manifest's build id matches; a download is checked
  against `files.sha256` before use. A stage whose own Ray tasks write into its output folder from other
  machines (ingest's shard tasks) needs `$SQS_SCRATCH` on a volume all nodes share.
"""

import hashlib
import importlib.metadata
import json
import os
import platform
import shutil
import tempfile
import uuid
from pathlib import Path

import pyarrow.fs as pafs

from sqs.pipeline.verify import CHECKSUMS, MANIFEST, ManifestUnreadable, local_problems, parse_manifest

KEY_VERSION = 2  # bump when the key recipe or the manifest layout changes: every cached output is then a miss
RUNS = "_runs"  # <root>/_runs/<run id>/: events.jsonl and logs/<node>.log (no stage is named like this)
PACKAGES = ("sqs", "ray", "torch", "numpy", "pyarrow", "zarr", "opencv-python-headless", "mcap", "gsplat")


def stage_key(stage: str, kind: str, params: dict, variant: dict, input_keys: dict, card: dict | None,
              code: str = "", data: str = "") -> str:
    """The cache key: 16 hex digits of the SHA-256 of everything that determines the stage's output."""
    recipe = {"v": KEY_VERSION, "stage": stage, "kind": kind, "params": params, "variant": variant,
              "inputs": input_keys, "card": card, "code": code, "data": data}
    blob = json.dumps(recipe, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def scratch_root() -> Path:
    """Local folder where stages compute when the root is remote, and where downloaded inputs are kept."""
    return Path(os.environ.get("SQS_SCRATCH") or Path(tempfile.gettempdir()) / "sqs-scratch")


def package_versions() -> dict:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return versions


class Store:
    """A run root: a pyarrow filesystem and the root's path inside it."""

    def __init__(self, fs: pafs.FileSystem, base: str, uri: str | None = None, scratch: str | Path | None = None):
        self.fs, self.base = fs, base.rstrip("/")
        self.uri = uri or self.base
        # Fixed where the Store is made (the driver) and shipped with it, so every stage task uses the same one.
        self.scratch = Path(scratch) if scratch else scratch_root()
        # Only a plain local filesystem lets a stage write in place and publish by rename.
        self.is_local = isinstance(fs, pafs.LocalFileSystem)

    @classmethod
    def from_uri(cls, root: str, scratch: str | Path | None = None) -> "Store":
        """`runs/x`, `/abs/runs`, `file:///abs/runs`, `s3://bucket/runs`, `gs://...`, or any fsspec URI."""
        if "://" not in root:
            path = str(Path(root).expanduser().resolve())
            return cls(pafs.LocalFileSystem(), path, path, scratch)
        try:
            fs, path = pafs.FileSystem.from_uri(root)
        except ValueError:  # pyarrow's ArrowInvalid: a protocol it does not know
            import fsspec  # protocols pyarrow lacks (memory://, az:// with adlfs, ...)

            ffs, path = fsspec.core.url_to_fs(root)
            fs = pafs.PyFileSystem(pafs.FSSpecHandler(ffs))
        return cls(fs, path, root, scratch)

    def __repr__(self):
        return f"Store({self.uri!r})"

    # -- paths ------------------------------------------------------------------------------------------------

    def path(self, *parts: str) -> str:
        return "/".join([self.base, *parts])

    def location(self, stage: str, key: str) -> str:
        """Human- and tool-readable address of a stage output (a local path or a URI)."""
        return f"{self.uri.rstrip('/')}/{stage}/{key}"

    def address(self, path: str) -> str:
        """A path in `self.fs` under the root as users name it: `s3://bucket/runs/...` for `bucket/runs/...`."""
        if self.is_local or not path.startswith(self.base):
            return path
        return self.uri.rstrip("/") + path[len(self.base):]

    def run_path(self, run_id: str, *parts: str) -> str:
        """`<root>/_runs/<run_id>/...`: a run's event log and its stages' logs."""
        return self.path(RUNS, run_id, *parts)

    def local_run_dir(self, run_id: str) -> Path:
        """Where this machine writes a run's logs: in the root itself when it is local, else in the scratch
        folder (then uploaded to `run_path`)."""
        return Path(self.run_path(run_id)) if self.is_local else self.scratch / RUNS / run_id

    def work_path(self, stage: str, key: str) -> str:
        """Persistent folder (in `self.fs`) for state that must survive a failed attempt, e.g. Ray Train
        checkpoints: `<root>/<stage>/<key>.work`. Removed once the stage succeeds."""
        return self.path(stage, key + ".work")

    def local_work_dir(self, stage: str, key: str) -> Path:
        """A local folder that survives a failed attempt (the completed shards of ingest and export): the work
        folder itself when the root is local, else `<scratch>/work/<stage>/<key>` on this machine. Removed once
        the stage succeeds. Only the holder of the key's lock writes in it."""
        return Path(self.work_path(stage, key)) if self.is_local else self.scratch / "work" / stage / key

    # -- reading ------------------------------------------------------------------------------------------------

    def exists(self, path: str) -> bool:
        return self.fs.get_file_info(path).type != pafs.FileType.NotFound

    def manifest(self, stage: str, key: str) -> dict | None:
        """The manifest of a finished stage output, or None (a cache miss). ManifestUnreadable (naming the file)
        when one is there but is no manifest: the output is corrupt, and the caller reports or recomputes it."""
        path = self.path(stage, key, MANIFEST)
        try:
            with self.fs.open_input_stream(path) as f:  # one request on an object store, not two
                data = f.read()
        except FileNotFoundError:
            return None
        return parse_manifest(data, self.address(path))

    def published(self, stage: str, key: str) -> dict | None:
        """`manifest`, with one that cannot be read counted as no output: what a run may serve (it then
        recomputes the output and replaces the damaged folder)."""
        try:
            return self.manifest(stage, key)
        except ManifestUnreadable:
            return None

    def lock_path(self, stage: str, key: str) -> str:
        """`<root>/<stage>/<key>.lock`: who computes this output now (lock.py)."""
        return self.path(stage, key + ".lock")

    def keys(self, stage: str) -> list[str]:
        """Keys of the finished outputs of `stage` in this root (any parameters)."""
        sel = pafs.FileSelector(self.path(stage), allow_not_found=True)
        found = []
        for info in self.fs.get_file_info(sel):
            name = info.base_name  # keys have no dot: .tmp-*, .old-*, *.work and *.lock are not outputs
            is_key = info.type == pafs.FileType.Directory and "." not in name
            if is_key and self.exists(self.path(stage, name, MANIFEST)):
                found.append(name)
        return sorted(found)

    def verified_dir(self, manifest: dict) -> Path:
        """`local_dir`, with every file's SHA-256 checked against the manifest before its first use in this
        process; CorruptOutput naming the output and its files otherwise. A cache hit checks sizes only, and a
        flipped byte keeps the size: a stage reading weights from such a copy would publish from damaged ones."""
        folder = self.local_dir(manifest)
        mark = (str(folder), manifest["build"], _stat_signature(folder))
        if mark in _VERIFIED:
            return folder
        problems = local_problems(folder, manifest)
        if problems:
            raise CorruptOutput(f"input {manifest.get('node', manifest['stage'])} "
                                f"({self.location(manifest['stage'], manifest['key'])})",
                                problems + [f"recompute it (sqs run ... --force {manifest['stage']})"])
        _VERIFIED.add(mark)
        return folder

    def local_dir(self, manifest: dict) -> Path:
        """A local folder holding the outputs that `manifest` describes, downloading them if the root is remote."""
        stage, key = manifest["stage"], manifest["key"]
        if self.is_local:
            return Path(self.path(stage, key))
        cached = self.scratch / "inputs" / stage / key
        if _build_id(cached) == manifest["build"]:
            return cached
        tmp = cached.with_name(f".tmp-{key}-{uuid.uuid4().hex[:8]}")
        tmp.mkdir(parents=True)  # pyarrow creates the folders below it, not the destination itself
        pafs.copy_files(self.path(stage, key), str(tmp), source_filesystem=self.fs,
                        destination_filesystem=pafs.LocalFileSystem())
        problems = local_problems(tmp, manifest)
        if _build_id(tmp) != manifest["build"]:
            problems.insert(0, f"{MANIFEST}: another build than the one asked for (republished meanwhile?)")
        if problems:
            shutil.rmtree(tmp, ignore_errors=True)
            raise CorruptOutput(self.location(stage, key), problems)
        if _build_id(cached) == manifest["build"]:  # another task on this machine got there first
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            _replace_dir(tmp, cached)
            # just checked, whole: verified_dir need not hash it again until a file changes
            _VERIFIED.add((str(cached), manifest["build"], _stat_signature(cached)))
        return cached

    # -- writing ------------------------------------------------------------------------------------------------

    def begin(self, stage: str, key: str) -> Path:
        """A fresh, empty local folder for the stage to write its outputs into. Call it holding the key's lock:
        the `.tmp-<key>-*` folders it removes belong to earlier holders, whose lock is gone."""
        tag = f".tmp-{key}-{uuid.uuid4().hex[:8]}"
        if self.is_local:
            folder = Path(self.path(stage)) / tag
            for stale in folder.parent.glob(f".tmp-{key}-*"):  # left by an interrupted attempt
                shutil.rmtree(stale, ignore_errors=True)
        else:
            folder = self.scratch / "build" / stage / tag
        folder.mkdir(parents=True)
        return folder

    def publish(self, folder: Path, manifest: dict) -> dict:
        """Make `folder` the output `<root>/<stage>/<key>/`: checksums, then manifest last. Returns the manifest."""
        stage, key = manifest["stage"], manifest["key"]
        manifest = dict(manifest, build=manifest.get("build") or uuid.uuid4().hex, outputs=write_checksums(folder))
        text = json.dumps(manifest, indent=2, sort_keys=True, default=str)
        if self.is_local:
            (folder / MANIFEST).write_text(text)
            _replace_dir(folder, Path(self.path(stage, key)))
        else:
            (folder / MANIFEST).write_text(text)
            self.upload_folder(folder, self.path(stage, key))
            # Keep the local copy as this machine's input cache for the stages downstream.
            _replace_dir(folder, self.scratch / "inputs" / stage / key)
        work = self.work_path(stage, key)
        if self.exists(work):
            self.fs.delete_dir(work)
        shutil.rmtree(self.local_work_dir(stage, key), ignore_errors=True)
        return manifest

    def write_text(self, path: str, text: str) -> None:
        parent = path.rsplit("/", 1)[0]
        self.fs.create_dir(parent, recursive=True)
        with self.fs.open_output_stream(path) as f:
            f.write(text.encode())

    def upload_folder(self, folder: Path, dest: str, last: str = MANIFEST) -> None:
        """Copy local `folder` to `dest` in the root, replacing what is there, with `folder/last` uploaded after
        everything else: a reader that finds `last` finds every other file too. The old `last` is deleted
        first, so a half-replaced folder never carries a manifest."""
        if self.exists(dest):
            if self.exists(f"{dest}/{last}"):
                self.fs.delete_file(f"{dest}/{last}")
            self.fs.delete_dir(dest)
        self.fs.create_dir(dest, recursive=True)
        held = folder / last
        aside = folder.with_name(f".{folder.name}-{last}-{uuid.uuid4().hex[:8]}")
        if held.exists():
            os.rename(held, aside)  # out of the tree copied in bulk
        try:
            pafs.copy_files(str(folder), dest, source_filesystem=pafs.LocalFileSystem(),
                            destination_filesystem=self.fs)
            if aside.exists():
                self.upload(aside, f"{dest}/{last}")
        finally:
            if aside.exists():
                os.rename(aside, held)

    def upload(self, local: Path, path: str) -> None:
        """Copy one local file to `path` in the root (logs, event logs)."""
        if self.is_local and Path(path).resolve() == Path(local).resolve():
            return
        self.fs.create_dir(path.rsplit("/", 1)[0], recursive=True)
        pafs.copy_files(str(local), path, source_filesystem=pafs.LocalFileSystem(), destination_filesystem=self.fs)


# (folder, build, its files' sizes and mtimes) of the outputs verified_dir checked in this process (a Ray worker
# runs many stage tasks): a file rewritten since changes its mtime, and is checked again
_VERIFIED: set[tuple] = set()


def _stat_signature(folder: Path) -> tuple:
    """(relative path, size, mtime ns) of every file under `folder`, sorted: a listing, no reads."""
    found = []
    for parent, _, files in os.walk(folder):
        for name in files:
            st = os.stat(os.path.join(parent, name))
            found.append((os.path.relpath(os.path.join(parent, name), folder), st.st_size, st.st_mtime_ns))
    return tuple(sorted(found))


class CorruptOutput(RuntimeError):
    """A published output whose files do not match its manifest."""

    def __init__(self, where: str, problems: list[str]):
        self.where, self.problems = where, problems
        super().__init__(f"{where}: {'; '.join(problems[:5])}" + (f" (+{len(problems) - 5} more)" if len(problems) > 5
                                                                 else ""))


def write_checksums(folder: Path) -> list[dict]:
    """Hash every file under `folder` into `files.sha256`; return one entry per top-level output.

    A top-level file's entry carries its own SHA-256. A top-level folder (a zarr store, say) carries its total
    size, its file count and the SHA-256 of its lines in `files.sha256`, so the manifest stays small however many
    chunk files the folder holds.
    """
    lines, entries = [], {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if rel in (MANIFEST, CHECKSUMS):
            continue
        digest, size = file_sha256(path), path.stat().st_size
        lines.append(f"{digest}  {rel}\n")
        top = rel.split("/", 1)[0]
        entry = entries.setdefault(top, {"path": top, "bytes": 0, "files": 0, "sha256": hashlib.sha256()})
        entry["bytes"] += size
        entry["files"] += 1
        entry["sha256"].update(lines[-1].encode())
        if rel == top:
            entry["sha256"] = digest
    (folder / CHECKSUMS).write_text("".join(lines))
    for entry in entries.values():
        if not isinstance(entry["sha256"], str):
            entry["sha256"] = entry["sha256"].hexdigest()
    return list(entries.values())


def file_sha256(path: Path) -> str:
    """The hex SHA-256 of a local file, read 1 MiB at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _build_id(folder: Path) -> str | None:
    path = folder / MANIFEST
    try:
        return parse_manifest(path.read_bytes(), str(path))["build"]
    except (OSError, ManifestUnreadable):
        return None


def _replace_dir(src: Path, dest: Path) -> None:
    """Rename `src` to `dest`, replacing what is there: `dest` is never a half-written folder."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if dest.exists():
        old = dest.with_name(f".old-{dest.name}-{uuid.uuid4().hex[:8]}")
        os.rename(dest, old)
    os.rename(src, dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
