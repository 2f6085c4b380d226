"""Ingest: a driving dataset -> zarr shards with projected LiDAR depth, one Ray task per shard.

`ingest(source, fmt, out)` writes
    out/shards/shard_<i>_<key>.zarr   one zarr v3 group per shard (see `sqs.data.shard`)
    out/frames/<scene>_<key>.zarr     with `sweeps`: one frame store per scene, every camera frame of the scene
                                      (keyframes and sweeps) once (see `sqs.data.frame_store`); the shards then
                                      hold each keyframe's frame indices instead of its images
    out/samples.parquet               one row per sample: token, scene, timestamp, split, shard, row, boxes
    out/quarantine.parquet            every input that could not be used: sample, file, field, reason, action
    out/manifest.json                 parameters, counts, shards, timings

MCAP recordings are first extracted into `out/mcap_cache/` (their keyframe JPEGs and LiDAR sweeps, with `sweeps`
every camera frame between keyframes too, as files, see
`sqs.data.mcap_reader`), so every format reaches the shard tasks as files; the cache is removed once the shards
are written.

A shard's key hashes its sample tokens and the parameters (a frame store's: its frames and the parameters), so a
rerun skips the shards and stores that are complete and rewrites only what changed. Bad input never stops the
run: it is quarantined with its reason and the rest lands.

`out` may hold other files: ingest removes only what it wrote, the shards and frame stores its previous
manifest.json lists or the work list (`out/.ingest-writing.json`) of an ingest that did not finish records; the
work list names every shard, frame store and cache before it is written, and goes once the manifest is
written. A non-empty `out` that is neither (a folder of the user's) is refused unless `overwrite`; then
manifest.json, samples.parquet, quarantine.parquet and the shards of the same names are replaced, and every
other file is left alone.
"""

from __future__ import annotations

import collections
import glob
import hashlib
import json
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sqs.data import frame_store, jpeg_array, mcap_reader, mmdet3d, nuscenes
from sqs.data.image_codec import DEFAULT_QUALITY, JPEG, ImageCodec, encode as encode_image
from sqs.data.card import NUSCENES_CAMERAS
from sqs.data.depth import project_depths
from sqs.data.files import read_image
from sqs.data.images import MAX_SIDE, ResizeCrop, decode_jpeg, jpeg_size, resize_crop
from sqs.data.lidar import load_sweep
from sqs.data.surroundocc import GRID, NOISE, load_occupancy
from sqs.data.sample import BadInput, BadInputError, Sample, check_sample
from sqs.data.shard import FORMAT_VERSION, OCCUPANCY_LABELS, TMP_MARK, write_shard
from sqs.progress import Meter

SKIPPED = "sample skipped"
SWEEP_SKIPPED = "sweep skipped, the loader pads from the frames that exist"
MCAP_CACHE = "mcap_cache"  # under the ingest output: MCAP images and sweeps extracted for the shard tasks
WORK_LIST = ".ingest-writing.json"  # under the ingest output while one runs: what it writes (see the module)
LOCK = ".lock"  # `sqs ingest --out DIR` holds DIR/.lock (and its temporaries) while it writes


class ForeignOutput(ValueError):
    """An ingest `out` that holds files and is not an ingest output: writing into it could replace a user's files."""


@dataclass
class Owned:
    """What ingest wrote under an output folder, and so may replace or remove: shard and frame store names, and
    caches (folders directly under the output)."""

    shards: set[str] = field(default_factory=set)
    frame_stores: set[str] = field(default_factory=set)
    caches: set[str] = field(default_factory=set)

    def __or__(self, other: "Owned") -> "Owned":
        return Owned(self.shards | other.shards, self.frame_stores | other.frame_stores, self.caches | other.caches)

    def to_dict(self) -> dict:
        return {"shards": sorted(self.shards), "frame_stores": sorted(self.frame_stores), "caches": sorted(self.caches)}
KEPT_WITHOUT_OCCUPANCY = "sample kept, occupancy set to ignore"


@dataclass(frozen=True)
class IngestParams:
    """What determines a shard's content (and so its key)."""

    image_size: tuple[int, int] = (256, 704)  # (H, W) of the shard images
    depth_range: tuple[float, float] = (1.0, 50.0)  # metres, [near, far)
    cameras: tuple[str, ...] = tuple(NUSCENES_CAMERAS)
    source: str = "nuscenes"
    image_codec: str = JPEG  # or "lossless" (sqs/data/image_codec.py)
    jpeg_quality: int = DEFAULT_QUALITY
    sweeps: bool = False  # every camera frame, keyframes and sweeps, into per-scene frame stores

    def __post_init__(self):
        self.codec  # noqa: B018 - refuses a codec or quality it cannot use, before any work
        check_image_size(self.image_size)

    @property
    def codec(self) -> ImageCodec:
        return ImageCodec(self.image_codec, self.jpeg_quality)


def check_image_size(size) -> None:
    """ValueError unless `size` is (H, W) with each side in 1..MAX_SIDE: a larger shard image could only come from
    images larger than any decoded, so every sample would be quarantined."""
    ok = len(size) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_SIDE for v in size)
    if not ok:
        raise ValueError(f"each side of the image size {size!r} must be 1..{MAX_SIDE} pixels (the largest image "
                         "decoded, sqs/data/images.py)")


@dataclass
class IngestSummary:
    samples: int
    shards: int
    quarantined: int
    skipped_shards: int
    seconds: float
    out: str
    quarantine: list[dict] = field(default_factory=list)
    task_nodes: dict = field(default_factory=dict)  # Ray node id -> shards written there by this call

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["samples_per_s"] = round(self.samples_per_s, 3)
        return d

    def __str__(self) -> str:
        lines = [f"ingest: {self.samples} samples in {self.shards} shards ({self.skipped_shards} already complete) "
                 f"in {self.seconds:.1f} s, {self.samples_per_s:.1f} samples/s -> {self.out}"]
        if self.quarantined:
            lines.append(f"ingest: {self.quarantined} inputs quarantined (see {self.out}/quarantine.parquet):")
            lines += [f"  {q['sample'] or '?'}: {q['file'] or '-'} [{q['field']}]: {q['reason']} ({q['action']})"
                      for q in self.quarantine[:20]]
            if self.quarantined > 20:
                lines.append(f"  ... and {self.quarantined - 20} more")
        return "\n".join(lines)


def read_source(source: str | Path, fmt: str, version: str | None = None, occupancy_root: str | Path | None = None,
                cameras: list[str] | None = None, cache: str | Path | None = None,
                sweeps: bool = False) -> tuple[list[Sample], list[BadInput]]:
    """The samples of a dataset and the inputs its reader could not use.

    `cache` is where the `mcap` reader extracts a recording's images and sweeps (required for that format only).
    `sweeps`: every sample also carries its camera sweeps (nuScenes' `prev` chain, mmdet3d's `sweeps` entries, an
    MCAP recording's camera frames between keyframes).
    """
    if fmt == "nuscenes":
        items = nuscenes.read_samples(source, version or _only_version(source), occupancy_root, cameras, sweeps)
    elif fmt == "mmdet3d":
        items = mmdet3d.read_samples(source, occupancy_root, cameras, sweeps)
    elif fmt == "mcap":
        if cache is None:
            raise ValueError("the mcap reader needs a cache folder to extract images and sweeps into")
        items = mcap_reader.read_samples(source, cache, occupancy_root, cameras, sweeps=sweeps)
    else:
        raise ValueError(f"unknown ingest format {fmt!r}; expected 'nuscenes', 'mmdet3d' or 'mcap'")
    samples, bad, scene_of = [], [], {}
    for item in items:
        if not isinstance(item, Sample):
            bad.append(item)
            continue
        try:  # a reader's value that shards or samples.parquet cannot hold must not reach them
            check_sample(item, str(source))
            if item.token in scene_of:
                raise BadInputError(BadInput(item.token, str(source), "token",
                                             f"duplicate sample token (first seen in scene {scene_of[item.token]!r})"))
        except BadInputError as e:
            bad.append(e.bad)
            continue
        scene_of[item.token] = item.scene
        samples.append(item)
    return samples, bad


def _only_version(root) -> str:
    versions = sorted(p.name for p in Path(root).glob("v1.0-*") if p.is_dir())
    if len(versions) != 1:
        raise ValueError(f"{root}: found table folders {versions}; name one with --version")
    return versions[0]


def ingest(source: str | Path, fmt: str, out: str | Path, *, image_size=(256, 704), shard_size: int = 32,
           workers: int | None = None, strict: bool = False, depth_range=(1.0, 50.0),
           occupancy_root: str | Path | None = None, version: str | None = None,
           cameras: list[str] | None = None, progress: bool | Callable[[str], None] = True,
           image_codec: str = JPEG, jpeg_quality: int = DEFAULT_QUALITY,
           sweeps: bool = False, overwrite: bool = False, report=None) -> IngestSummary:
    """Turn `source` (nuScenes tables, mmdet3d infos or MCAP recordings) into shards under `out` (see the module).

    Runs one Ray task per shard (and with `sweeps`, first one per scene's frame store), at most `workers` at once
    (default: the cluster's CPUs). Raises `ValueError` after writing everything if `strict` and anything was
    quarantined; `ForeignOutput` before writing anything if `out` holds files and is no ingest output, unless
    `overwrite` (see the module). `report` (sqs/progress.py) is told the samples written as the shards go.
    """
    import ray

    start = time.perf_counter()
    say = _printer(progress)
    params = IngestParams(tuple(image_size), tuple(depth_range), tuple(cameras or NUSCENES_CAMERAS), fmt,
                          image_codec, int(jpeg_quality), bool(sweeps))
    out = Path(out)
    owned = claim_output(out, overwrite)
    caches = {MCAP_CACHE} if fmt == "mcap" else set()
    write_work_list(out, owned | Owned(caches=caches))  # before read_source extracts into the cache
    remove_temporaries(out, {"manifest.json", "samples.parquet", "quarantine.parquet", WORK_LIST})  # a killed run's
    shard_dir = out / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)

    samples, bad = read_source(source, fmt, version, occupancy_root, list(params.cameras), out / MCAP_CACHE,
                               params.sweeps)
    quarantine = [_record(b, SKIPPED) for b in bad]
    quarantine += [_record(note, SWEEP_SKIPPED) for s in samples for note in s.notes]
    groups = [samples[i:i + shard_size] for i in range(0, len(samples), shard_size)]
    stores = _plan_frame_stores(samples, params) if params.sweeps else {}
    store_of = {t: name for name, (_, _, tokens) in stores.items() for t in tokens}
    names = [f"shard_{i:05d}_{_shard_key(g, params, store_of)}.zarr" for i, g in enumerate(groups)]
    writes = owned | Owned(set(names), set(stores), caches)
    write_work_list(out, writes)  # before any shard or store is written
    leftovers = remove_temporaries(shard_dir, writes.shards)
    if leftovers:
        say(f"ingest: removed {len(leftovers)} partial shard(s) left by a killed writer")
    say(f"ingest: {len(samples)} samples ({len(bad)} unreadable) from {source} -> {len(groups)} shards"
        + (f", {len(stores)} frame stores" if params.sweeps else ""))

    if not ray.is_initialized():
        ray.init()
    workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    index_of = {}
    if not params.sweeps:
        if owned.frame_stores:  # an earlier run's, now orphans
            remove_named(out / frame_store.FRAMES_DIR, owned.frame_stores)
            _remove_if_empty(out / frame_store.FRAMES_DIR)
    else:
        quarantine += _run_frame_stores(stores, out / frame_store.FRAMES_DIR, params, workers, owned.frame_stores)
        index_of = {s.token: frame_store.keyframe_index(stores[store_of[s.token]][1], s) for s in samples}
    results, skipped = _run_shards(groups, names, shard_dir, params, workers, say, len(samples), index_of,
                                   report)
    # A shard task killed with its node mid-write (and retried elsewhere) leaves its temporary behind.
    remove_temporaries(shard_dir, set(names))

    rows = []
    for name, group, result in zip(names, groups, results):
        quarantine += result["quarantine"]
        by_token = {s.token: s for s in group}
        rows += [(by_token[t], name, r, store_of.get(t, "")) for r, t in enumerate(result["tokens"])]
    if not rows:  # not an output: a manifest would let pre-training fail much later, far from the cause
        _write_quarantine_table(out / "quarantine.parquet", quarantine)  # what was wrong, to look at
        raise ValueError(_nothing_usable(source, quarantine, out))  # an earlier output keeps its shards, manifest
    remove_named(shard_dir, owned.shards - set(names))  # an earlier ingest's, with other samples or parameters
    _write_samples_table(out / "samples.parquet", rows)
    _write_quarantine_table(out / "quarantine.parquet", quarantine)
    summary = IngestSummary(
        samples=len(rows), shards=len(names), quarantined=len(quarantine), skipped_shards=skipped,
        seconds=time.perf_counter() - start, out=str(out), quarantine=quarantine,
        task_nodes=dict(collections.Counter(r["node"] for r in results if r.get("node"))),
    )
    _write_manifest(out / "manifest.json", source, params, shard_size, names, summary, sorted(stores))
    remove_named(out, writes.caches)  # every shard that needed them is written
    (out / WORK_LIST).unlink()  # the manifest now says what is ingest's
    say(str(summary))
    if strict and quarantine:
        raise ValueError(f"ingest --strict: {len(quarantine)} inputs quarantined, first: "
                         f"{quarantine[0]['sample']}: {quarantine[0]['file']} [{quarantine[0]['field']}]: "
                         f"{quarantine[0]['reason']}")
    return summary


def _nothing_usable(source, quarantine: list[dict], out: Path) -> str:
    if not quarantine:
        return f"ingest: {source} holds no sample (its tables list none)"
    first = quarantine[0]
    return (f"ingest: no usable sample in {source}: all {len(quarantine)} inputs quarantined (see "
            f"{out / 'quarantine.parquet'}), first: {first['sample'] or '?'}: {first['file'] or '-'} "
            f"[{first['field']}]: {first['reason']}")


def _printer(progress) -> Callable[[str], None]:
    if callable(progress):
        return progress
    if progress:
        return lambda line: print(line, file=sys.stderr, flush=True)
    return lambda line: None


def _shard_key(group: list[Sample], params: IngestParams, store_of: dict[str, str]) -> str:
    h = hashlib.sha256(json.dumps([FORMAT_VERSION, asdict(params), [s.token for s in group],
                                   [s.occupancy_path != "" for s in group],
                                   [store_of.get(s.token, "") for s in group]]).encode())
    return h.hexdigest()[:10]


def _plan_frame_stores(samples: list[Sample], params: IngestParams) -> dict[str, tuple]:
    """store name -> (scene, channel -> frames, sample tokens): one store per scene, named by its content."""
    by_scene: dict[str, list[Sample]] = {}
    for s in samples:
        by_scene.setdefault(s.scene, []).append(s)
    stores = {}
    for scene, group in by_scene.items():
        frames = frame_store.scene_frames(group, list(params.cameras))
        content = [FORMAT_VERSION, asdict(params), scene,
                   {c: [(f.path, f.timestamp, f.cam2global.round(9).tolist(), f.intrinsics.round(9).tolist())
                        for f in fs] for c, fs in frames.items()}]
        key = hashlib.sha256(json.dumps(content).encode()).hexdigest()[:10]
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in scene)[:64]
        stores[f"{safe}_{key}.zarr"] = (scene, frames, [s.token for s in group])
    return stores


def _run_frame_stores(stores: dict[str, tuple], folder: Path, params: IngestParams, workers: int,
                      earlier: set[str]) -> list[dict]:
    """Write every missing frame store (one Ray task per scene, at most `workers` in flight), remove the `earlier`
    ones (an earlier ingest's) not among them; the quarantine records of every store's unreadable frames."""
    import ray
    import zarr

    folder.mkdir(parents=True, exist_ok=True)
    remove_temporaries(folder, set(stores) | earlier)
    task = ray.remote(num_cpus=1, max_retries=3)(_write_one_frame_store)
    records, pending, todo = [], {}, []
    for name, (scene, frames, _) in stores.items():
        try:
            records += list(zarr.open_group(str(folder / name), mode="r").attrs["quarantine"])
        except Exception:  # noqa: BLE001 - absent or unreadable: (re)write it
            todo.append((name, scene, frames))
    while todo or pending:
        while todo and len(pending) < workers:
            name, scene, frames = todo.pop(0)
            pending[task.remote(str(folder / name), scene, frames, params)] = name
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            name = pending.pop(ref)
            try:
                records += ray.get(ref)
            except Exception as e:
                raise RuntimeError(f"ingest: writing frame store {name} failed: {_one_line(e)}") from e
    remove_named(folder, earlier - set(stores))
    return records


def _write_one_frame_store(path: str, scene: str, frames: dict, params: IngestParams) -> list[dict]:
    import cv2

    cv2.setNumThreads(1)
    return frame_store.write_frame_store(path, scene, frames, params.image_size, params.codec)


def _run_shards(groups, names, shard_dir: Path, params: IngestParams, workers: int, say, total: int,
                index_of: dict[str, np.ndarray], report=None):
    """Write every missing shard with at most `workers` Ray tasks in flight; (per-shard results, skipped count).
    `report` (sqs/progress.py) is told the samples done, from the shard tasks' counter."""
    import ray

    results: list[dict | None] = [None] * len(groups)
    todo = []
    for i, name in enumerate(names):
        existing = _existing(shard_dir / name)
        if existing is None:
            todo.append(i)
        else:
            results[i] = existing
    done = sum(len(r["tokens"]) + _skipped_in(r) for r in results if r is not None)
    counter = _Counter.remote() if todo else None
    pending: dict = {}
    tracker = _Progress(total, done, say)
    meter = Meter(total, report, unit="sample")
    meter.update(done)
    # SPREAD: on a cluster the shard tasks (decode-bound, each with its own reads) go to every node rather than
    # packing onto the ingest task's; on one machine it changes nothing.
    task = ray.remote(num_cpus=1, max_retries=3, scheduling_strategy="SPREAD")(_write_one_shard)
    while todo or pending:
        while todo and len(pending) < workers:
            i = todo.pop(0)
            index = {s.token: index_of[s.token] for s in groups[i] if s.token in index_of}
            pending[task.remote(groups[i], str(shard_dir / names[i]), params, counter, index)] = i
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in ready:
            i = pending.pop(ref)
            try:
                results[i] = ray.get(ref)
            except Exception as e:
                raise RuntimeError(f"ingest: writing shard {names[i]} failed: {_one_line(e)}") from e
        if counter is not None:
            try:
                written = done + ray.get(counter.value.remote())
                tracker.update(written)
                meter.update(written)
            except ray.exceptions.RayError:  # lost with its node: progress lines stop, the shards go on
                counter = None
    meter.update(total)
    return results, sum(1 for r in results if r["skipped"])


def _one_line(e: Exception) -> str:
    """A failed Ray task's error as one line, its cause's type and message: Ray's own message holds the remote
    traceback (kept in the chained exception, which the stage's log shows whole)."""
    cause = getattr(e, "cause", None)
    e = cause if isinstance(cause, BaseException) else e
    lines = [line for line in str(e).splitlines() if line.strip()]
    return f"{type(e).__name__}: {lines[0] if lines else ''}"


def _skipped_in(result: dict) -> int:
    return sum(1 for q in result["quarantine"] if q["action"] == SKIPPED)


def _existing(path: Path) -> dict | None:
    """The result of a complete shard already on disk, or None."""
    if not path.is_dir():
        return None
    import zarr

    try:
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
        return {"tokens": list(attrs["tokens"]), "quarantine": list(attrs.get("quarantine", [])), "skipped": True}
    except Exception:
        return None  # unreadable: rewrite it


# -- what is ingest's under its output (see the module) --------------------------------------------------------

def claim_output(out: Path, overwrite: bool = False) -> Owned:
    """What earlier ingests wrote under `out`, from its manifest.json and its work list; ForeignOutput when `out`
    holds anything (but the lock) and neither says it is an ingest output, unless `overwrite`."""
    owned, found, unreadable = Owned(), False, []
    for path in (out / "manifest.json", out / WORK_LIST):
        if not path.exists():
            continue
        try:
            owned |= _read_owned(path)
            found = True
        except (OSError, ValueError) as e:
            unreadable.append(str(e))
    if found or overwrite or not out.is_dir():
        return owned
    others = sorted(p.name for p in out.iterdir() if not p.name.startswith(LOCK))
    if others:
        shown = ", ".join(others[:5]) + (f" and {len(others) - 5} more" if len(others) > 5 else "")
        why = f" ({'; '.join(unreadable)})" if unreadable else f" (no manifest.json or {WORK_LIST} of one)"
        raise ForeignOutput(f"{out}: holds {shown} and is not an ingest output{why}; ingest writes into an empty "
                            "folder or its own output: name another --out, or pass --overwrite to write beside "
                            "these files (ingest replaces only files of its own names)")
    return owned


def _read_owned(path: Path) -> Owned:
    """The names an ingest manifest or work list records; ValueError naming `path` when it is neither."""
    from sqs.data.files import read_capped

    try:
        record = json.loads(read_capped(path, 64 << 20, "ingest record"))
    except ValueError as e:
        raise ValueError(f"{path}: unreadable ({e})") from None
    if not isinstance(record, dict) or (path.name == "manifest.json" and record.get("stage") != "ingest"):
        raise ValueError(f"{path}: not the manifest of an ingest")
    return Owned(_names(record, "shards", path), _names(record, "frame_stores", path),
                 set(_names(record, "caches", path)) & {MCAP_CACHE})


def _names(record: dict, key: str, path: Path) -> set[str]:
    """`record[key]`, a list of folder names; a name with a path in it (`../x`) would aim a removal elsewhere."""
    names = record.get(key, [])
    ok = isinstance(names, list) and all(isinstance(n, str) and n not in ("", ".", "..") and "/" not in n
                                         and "\\" not in n for n in names)
    if not ok:
        raise ValueError(f"{path}: {key!r} is not a list of folder names")
    return set(names)


def write_work_list(out: Path, writes: Owned) -> None:
    """Record what this ingest may write under `out`, before writing it (replaced in one rename)."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f"{WORK_LIST}{TMP_MARK}{os.getpid()}"
    tmp.write_text(json.dumps(writes.to_dict()))
    os.replace(tmp, out / WORK_LIST)


def remove_temporaries(folder: Path, names: set[str]) -> list[str]:
    """Delete the `<name>.tmp-*` leftovers of killed writers of `names` in `folder`; returns what was removed."""
    removed = []
    for name in sorted(names):
        for p in folder.glob(f"{glob.escape(name)}{TMP_MARK}*"):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p.name)
    return removed


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()  # only ever succeeds on an empty folder
    except OSError:
        pass


def remove_named(folder: Path, names: set[str]) -> None:
    """Delete `folder/<name>` for each of `names` (folders ingest wrote)."""
    for name in names:
        shutil.rmtree(folder / name, ignore_errors=True)


class _Progress:
    """samples/s and an ETA on one line, at most every 2 s."""

    def __init__(self, total: int, done: int, say):
        self.total, self.start_done, self.say = total, done, say
        self.t0 = self.last = time.perf_counter()

    def update(self, done: int) -> None:
        now = time.perf_counter()
        if now - self.last < 2.0 or done >= self.total:
            return
        self.last = now
        rate = (done - self.start_done) / (now - self.t0)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        self.say(f"ingest: {done}/{self.total} samples, {rate:.1f} samples/s, ETA {eta:.0f} s")


def _counter_class():
    import ray

    @ray.remote(num_cpus=0)
    class Counter:
        def __init__(self):
            self.n = 0

        def add(self, k: int = 1) -> None:
            self.n += k

        def value(self) -> int:
            return self.n

    return Counter


class _LazyCounter:
    """Defers `ray.remote` so importing this module does not import Ray."""

    _cls = None

    def remote(self):
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        if self._cls is None:
            type(self)._cls = _counter_class()
        # Beside the task that reads it: a node running only shard tasks can die without taking it along.
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
        return self._cls.options(scheduling_strategy=here).remote()


_Counter = _LazyCounter()


def _write_one_shard(group: list[Sample], path: str, params: IngestParams, counter=None,
                     frame_index: dict[str, np.ndarray] | None = None) -> dict:
    """Ray task: decode, resize/crop, project and write one shard. Returns its tokens and quarantined inputs.

    `frame_index`: token -> (N,) rows of the sample's cameras in its frame store, when the images live there.
    """
    import cv2

    cv2.setNumThreads(1)  # one task per core; OpenCV's own threads would oversubscribe
    kept, quarantine, converted = [], [], []
    for sample in group:
        try:
            arrays, notes = convert_sample(sample, params, (frame_index or {}).get(sample.token))
        except BadInputError as e:
            quarantine.append(_record(e.bad, SKIPPED))
        except Exception as e:  # noqa: BLE001 - one sample's surprise must not cost the shard its other samples
            quarantine.append(_record(BadInput(sample.token, "", "convert_sample", _reason(e)), SKIPPED))
        else:
            kept.append(sample.token)
            converted.append(arrays)
            quarantine += notes
        if counter is not None:
            counter.add.remote(1)
    if converted:
        stacked = {k: np.stack([c[k] for c in converted]) for k in converted[0] if k != "jpeg"}
        if "jpeg" in converted[0]:
            stacked["jpeg"], stacked["jpeg_length"] = jpeg_array.pack([c["jpeg"] for c in converted])
        write_shard(path, stacked, _attrs(params, kept, quarantine))
    import ray

    node = ray.get_runtime_context().get_node_id()  # where it ran, for the run's event log (task_nodes)
    return {"tokens": kept, "quarantine": quarantine, "skipped": False, "node": node}


def _attrs(params: IngestParams, tokens: list[str], quarantine: list[dict]) -> dict:
    h, w = params.image_size
    return {
        "tokens": tokens,
        "cameras": list(params.cameras),
        "image_size": [h, w],
        "image_codec": params.codec.to_dict(),
        "depth_range": list(params.depth_range),
        "source": params.source,
        "format_version": FORMAT_VERSION,
        "occupancy_labels": OCCUPANCY_LABELS,
        "quarantine": quarantine,
    }


def convert_sample(sample: Sample, params: IngestParams,
                   frame_index: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], list[dict]]:
    """One sample's shard rows: images, depth, calibration (and occupancy); plus notes on inputs kept partially.

    The images are `images` (N,H,W,3) for the lossless codec, `jpeg` (N files) and `jpeg_corner` (N,2) for JPEG,
    or only `frame_index` (N,) when given (they are in the scene's frame store; each is still decoded here, so
    a damaged keyframe costs its sample). Raises BadInputError naming the file and field when the sample cannot
    be used.
    """
    out_h, out_w = params.image_size
    points = _read(sample, sample.lidar_path, "lidar_path", load_sweep)
    codec = params.codec
    images, jpegs, corners, Ks, cam2lidar = [], [], [], [], []
    for cam in sample.cameras:
        data = _read(sample, cam.path, f"{cam.channel}.filename", read_image)  # a regular file, under a size cap
        try:
            full_h, full_w = jpeg_size(data, (cam.height, cam.width) if cam.width and cam.height else None)
            rc = ResizeCrop.fit(full_h, full_w, out_h, out_w)
            image, _, _ = decode_jpeg(data, rc.scale)
        except Exception as e:  # noqa: BLE001 - whatever a damaged image provokes in the decoder
            raise BadInputError(BadInput(sample.token, cam.path, f"{cam.channel}.image", _reason(e))) from None
        image = resize_crop(image, full_h, full_w, rc)
        if frame_index is None and codec.kind == JPEG:
            jpeg, corner = encode_image(data, image, rc, codec)
            jpegs.append(jpeg)
            corners.append(corner)
        elif frame_index is None:
            images.append(image)
        Ks.append(rc.intrinsics(cam.intrinsics))
        cam2lidar.append(cam.cam2lidar)
    Ks, cam2lidar = np.stack(Ks), np.stack(cam2lidar)
    depth = project_depths(points, cam2lidar, Ks, out_h, out_w, params.depth_range)
    if frame_index is not None:
        arrays = {"frame_index": np.asarray(frame_index, dtype=np.int32)}
    elif codec.kind == JPEG:
        arrays = {"jpeg": jpegs, "jpeg_corner": np.array(corners, dtype=np.int32)}
    else:
        arrays = {"images": np.stack(images)}
    arrays |= {
        "depth": depth.astype(np.float16),
        "intrinsics": Ks,
        "cam2lidar": cam2lidar,
        "lidar2ego": sample.lidar2ego,
        "ego2global": sample.ego2global,
        "timestamps": np.int64(sample.timestamp),
    }
    notes = []
    if sample.occupancy_path:
        try:
            arrays["occupancy"] = load_occupancy(sample.occupancy_path)
        except (OSError, ValueError) as e:
            arrays["occupancy"] = np.full(GRID, NOISE, dtype=np.uint8)
            notes.append(_record(BadInput(sample.token, sample.occupancy_path, "occupancy", _reason(e)),
                                 KEPT_WITHOUT_OCCUPANCY))
    return arrays, notes


def _read(sample: Sample, path: str, field: str, load):
    try:
        return load(path)
    except Exception as e:  # noqa: BLE001 - whatever a damaged file provokes in its loader
        raise BadInputError(BadInput(sample.token, path, field, _reason(e))) from None


def _reason(e: Exception) -> str:
    """The message of an expected error (OSError, ValueError); an unexpected type is named: `KeyError: 'x'`."""
    if isinstance(e, FileNotFoundError):
        return "file not found"
    if isinstance(e, (OSError, ValueError)):
        return str(e) or type(e).__name__
    return f"{type(e).__name__}: {e}"


def _record(bad: BadInput, action: str) -> dict:
    return {"sample": bad.sample, "file": bad.file, "field": bad.field, "reason": bad.reason, "action": action}


_VEC = lambda n: pa.list_(pa.list_(pa.float64(), n))  # noqa: E731

SAMPLES_SCHEMA = pa.schema([
    ("token", pa.string()), ("scene", pa.string()), ("timestamp", pa.int64()), ("split", pa.string()),
    ("shard", pa.string()), ("row", pa.int32()), ("frames", pa.string()),
    ("box_center", _VEC(3)), ("box_size", _VEC(3)), ("box_yaw", pa.list_(pa.float64())),
    ("box_velocity", _VEC(2)), ("box_label", pa.list_(pa.string())), ("box_category", pa.list_(pa.string())),
    ("box_num_lidar_pts", pa.list_(pa.int64())), ("box_token", pa.list_(pa.string())),
])

QUARANTINE_SCHEMA = pa.schema([
    ("sample", pa.string()), ("file", pa.string()), ("field", pa.string()), ("reason", pa.string()),
    ("action", pa.string()),
])


def _write_samples_table(path: Path, rows: list[tuple[Sample, str, int, str]]) -> None:
    """samples.parquet: boxes in the LiDAR frame as nested lists (centre, w/l/h, yaw, velocity, class...), and
    `frames`, the sample's frame store under frames/ ("" when its images are in its shard)."""
    cols = {name: [] for name in SAMPLES_SCHEMA.names}
    for s, shard, row, frames in rows:
        b = s.boxes
        for name, value in [
            ("token", s.token), ("scene", s.scene), ("timestamp", s.timestamp), ("split", s.split),
            ("shard", shard), ("row", row), ("frames", frames), ("box_center", b.centers.tolist()),
            ("box_size", b.sizes.tolist()),
            ("box_yaw", b.yaws.tolist()), ("box_velocity", b.velocities.tolist()), ("box_label", b.labels),
            ("box_category", b.categories), ("box_num_lidar_pts", b.num_lidar_pts.tolist()),
            ("box_token", b.tokens),
        ]:
            cols[name].append(value)
    _atomic_parquet(pa.table(cols, schema=SAMPLES_SCHEMA), path)


def _write_quarantine_table(path: Path, records: list[dict]) -> None:
    cols = {name: [r[name] for r in records] for name in QUARANTINE_SCHEMA.names}
    _atomic_parquet(pa.table(cols, schema=QUARANTINE_SCHEMA), path)


def _atomic_parquet(table: pa.Table, path: Path) -> None:
    tmp = path.with_name(path.name + TMP_MARK + str(os.getpid()))
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _write_manifest(path: Path, source, params: IngestParams, shard_size: int, names: list[str],
                    summary: IngestSummary, frame_stores: list[str]) -> None:
    import ray
    import zarr

    manifest = {
        "stage": "ingest",
        "source": str(source),
        "params": {**asdict(params), "shard_size": shard_size},
        "format_version": FORMAT_VERSION,
        "shards": names,
        "frame_stores": frame_stores,
        "summary": {k: v for k, v in summary.to_dict().items() if k != "quarantine"},
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "zarr": zarr.__version__,
                     "pyarrow": pa.__version__, "ray": ray.__version__},
    }
    tmp = path.with_name(path.name + TMP_MARK + str(os.getpid()))
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, path)
