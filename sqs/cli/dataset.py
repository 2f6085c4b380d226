"""`sqs synth`, `sqs ingest` and `sqs inspect`: the verbs that write or read a dataset."""

import shutil
import sys

from sqs.cli.common import image_size, init_ray, jpeg_quality, positive_int


def add_parsers(verbs) -> None:
    p = verbs.add_parser("synth", help="write a synthetic nuScenes-layout dataset",
                         description="Write procedural driving scenes in the nuScenes layout (with occupancy).")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scenes", type=positive_int, default=2)
    p.add_argument("--samples-per-scene", type=positive_int, default=4, help="keyframes per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=image_size, default=(900, 1600), metavar="HxW", help="camera images (900x1600)")
    p.add_argument("--sweeps", action="store_true",
                   help="also write 12 Hz camera sweeps between the 2 Hz keyframes (about 6x the rendering)")
    # The names of sqs/data/synthetic/worlds.py WORLDS, spelt out so that `sqs --help` imports no generator.
    p.add_argument("--world", choices=("classic", "varied"), default="classic",
                   help="classic: one street for every scene, solids filled in the occupancy (the recorded "
                        "results' world); varied: a street drawn per scene, surface occupancy as SurroundOcc's")
    p.set_defaults(func=cmd_synth)

    p = verbs.add_parser("ingest", help="dataset -> zarr shards with LiDAR depth",
                         description="Convert nuScenes tables, mmdet3d infos or MCAP recordings into zarr shards, "
                                     "samples.parquet, quarantine.parquet and manifest.json under --out.")
    p.add_argument("--source", required=True, help="dataset root (mcap: a folder of .mcap files, or one)")
    p.add_argument("--format", required=True, choices=["nuscenes", "mmdet3d", "mcap"])
    p.add_argument("--out", required=True, help="output folder, or a URI such as s3://BUCKET/dataset (written "
                   "under $SQS_SCRATCH, then uploaded with manifest.json last)")
    p.add_argument("--image-size", type=image_size, default=(256, 704), metavar="HxW", help="shard images (256x704)")
    p.add_argument("--shard-size", type=positive_int, default=32, help="samples per shard (32)")
    p.add_argument("--workers", type=positive_int, default=None, help="shard tasks at once (default: the CPUs)")
    p.add_argument("--strict", action="store_true", help="exit 1 if any input was quarantined")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out that is not an ingest output (its other files are left alone)")
    p.add_argument("--occupancy-root", default=None, help="SurroundOcc samples folder")
    p.add_argument("--version", default=None, help="nuScenes table folder, e.g. v1.0-trainval")
    p.add_argument("--sweeps", action="store_true",
                   help="store every camera frame (keyframes and sweeps: nuScenes' prev chains, mmdet3d's sweeps, "
                        "an MCAP recording's frames between keyframes) once, in per-scene frame stores")
    p.add_argument("--image-codec", choices=["jpeg", "lossless"], default="jpeg",
                   help="shard and frame-store images: JPEG-coded (default) or lossless pixels")
    p.add_argument("--jpeg-quality", type=jpeg_quality, default=None,
                   help="quality of re-encoded JPEGs, 1-100 (default: the measured choice, docs/storage.md)")
    p.set_defaults(func=cmd_ingest)
    p = verbs.add_parser("inspect", help="summarise an ingest output and draw one sample",
                         description="Print what an ingest output folder holds (samples per split, shards, "
                                     "quarantined inputs, LiDAR coverage) and write a picture of one sample: "
                                     "each camera beside its projected LiDAR depth.")
    p.add_argument("dataset", metavar="DATASET_DIR", help="an ingest output folder (with samples.parquet)")
    p.add_argument("--sample", default="0", help="row index or sample token (0)")
    p.add_argument("--out", default=None, metavar="FILE.png", help="where to write the picture")
    p.set_defaults(func=cmd_inspect)


def cmd_synth(args, stages=None) -> int:
    from sqs.data.synthetic import write_dataset

    summary = write_dataset(args.out, scenes=args.scenes, samples_per_scene=args.samples_per_scene, seed=args.seed,
                            image_size=args.image_size, sweeps=args.sweeps, world=args.world)
    h, w = summary["image_size"]
    tables = ", ".join(f"{n} {summary['tables'][n]}" for n in ("scene", "sample", "sample_data", "sample_annotation"))
    print(f"synth: {summary['keyframes']} keyframes ({args.scenes} scenes x {args.samples_per_scene}), six {w}x{h} "
          f"cameras and LIDAR_TOP{', with ' + str(summary['sweeps']) + ' camera sweeps' if args.sweeps else ''}, "
          f"in the {args.world} world, in {summary['seconds']:.1f} s -> {args.out} ({summary['version']}: {tables})")
    return 0


def cmd_ingest(args, stages=None) -> int:
    """`--out DIR` writes in place; `--out s3://BUCKET/x` (any URI a run root takes) writes into a local folder
    under $SQS_SCRATCH, then uploads it with manifest.json last (cache.Store.upload_folder)."""
    import hashlib
    from pathlib import Path

    from sqs.data.image_codec import DEFAULT_QUALITY
    from sqs.data.ingest import ForeignOutput, check_image_size, claim_output, ingest
    from sqs.pipeline.cache import scratch_root
    from sqs.pipeline.graph import PipelineError
    from sqs.pipeline.lock import FileLock, describe

    try:  # before the lock and Ray: a size no image can fill would quarantine every sample
        check_image_size(args.image_size)
    except ValueError as e:
        raise PipelineError(f"--image-size {args.image_size[0]}x{args.image_size[1]}: {e}") from None
    store = None
    if "://" in args.out:
        store = _store_for_out(args.out)
        local = scratch_root() / "ingest-out" / hashlib.sha256(args.out.encode()).hexdigest()[:16]
    else:
        local = Path(args.out)
    # One writer per output folder: a second `sqs ingest --out` on it waits (the pipeline's ingest stage takes
    # its key's lock the same way). For a URI the lock is on this machine's folder: one machine per URI.
    local.mkdir(parents=True, exist_ok=True)
    lock = FileLock.at(local / ".lock", run_id=f"sqs-ingest-{args.format}")
    lock.acquire(on_wait=lambda h: print(f"sqs ingest: {args.out} is being written by {describe(h)}; waiting",
                                         file=sys.stderr, flush=True))
    try:
        # ingest prints its progress and its summary (with the quarantined inputs) to stderr, and raises under
        # --strict once everything is written if anything was quarantined.
        target = local / "out" if store else local
        try:  # a --out of the user's files is bad usage, said before Ray starts (ingest checks it again)
            claim_output(target, args.overwrite)
        except ForeignOutput as e:
            raise PipelineError(str(e)) from None
        init_ray()
        ingest(args.source, args.format, target, image_size=args.image_size,
               shard_size=args.shard_size, workers=args.workers, strict=args.strict,
               occupancy_root=args.occupancy_root, version=args.version, sweeps=args.sweeps,
               image_codec=args.image_codec, jpeg_quality=args.jpeg_quality or DEFAULT_QUALITY,
               overwrite=args.overwrite)
        if store is not None:
            store.upload_folder(local / "out", store.base)
            print(f"sqs ingest: uploaded to {args.out} (manifest.json last)", file=sys.stderr)
    finally:
        lock.release()
    if store is not None:
        shutil.rmtree(local, ignore_errors=True)  # kept on failure: a rerun writes only the missing shards
    return 0


def _store_for_out(uri: str):
    """The Store of an `--out` URI, or a PipelineError (exit 2) saying why it cannot be written."""
    import pyarrow.fs as pafs

    from sqs.pipeline.cache import Store
    from sqs.pipeline.graph import PipelineError

    try:
        store = Store.from_uri(uri)
    except Exception as e:  # an unknown protocol, a malformed URI, a missing fsspec backend
        raise PipelineError(f"--out {uri}: not a filesystem this machine can write ({type(e).__name__}: {e})")
    if "/" not in store.base.strip("/"):  # replacing a bucket's root would delete the whole bucket
        raise PipelineError(f"--out {uri}: name a folder inside the bucket, e.g. {uri.rstrip('/')}/dataset")
    bucket = store.base.strip("/").split("/")[0]
    try:  # before the ingest, not after it: a missing bucket, missing credentials, no network
        found = store.fs.get_file_info(bucket).type != pafs.FileType.NotFound
    except OSError as e:
        raise RuntimeError(f"--out {uri}: cannot reach the store ({e})") from e
    if not found and not store.is_local:
        raise RuntimeError(f"--out {uri}: cannot reach the store: there is no bucket {bucket!r}")
    return store


def cmd_inspect(args, stages=None) -> int:
    from collections import Counter
    from pathlib import Path

    import pyarrow.parquet as pq

    from sqs.data.dataset import ShardDataset
    from sqs.data.preview import camera_sheet, write_png

    root = Path(args.dataset)
    ds = ShardDataset(root)
    splits = Counter(row["split"] for row in ds.rows)
    shards = sorted({row["shard"] for row in ds.rows})
    quarantined = pq.read_table(root / "quarantine.parquet") if (root / "quarantine.parquet").exists() else None
    print(f"{root}: {len(ds)} samples ({', '.join(f'{k} {v}' for k, v in sorted(splits.items()))}) in "
          f"{len(shards)} shards; {0 if quarantined is None else len(quarantined)} quarantined inputs")
    index = int(args.sample) if args.sample.isdigit() else next(
        (i for i, row in enumerate(ds.rows) if row["token"] == args.sample), None)
    if index is None or not 0 <= index < len(ds):
        raise ValueError(f"{root}: no sample {args.sample!r} (rows 0..{len(ds) - 1} or a token)")
    item = ds[index]
    depth = item["depth"].numpy()
    boxes = item["boxes"]["labels"]
    print(f"sample {item['token']} ({ds.rows[index]['scene']}, {ds.rows[index]['split']}): "
          f"{len(boxes)} boxes, {100 * (depth > 0).mean():.2f} % of pixels with a LiDAR return, "
          f"depth {depth[depth > 0].min():.1f}-{depth.max():.1f} m" if (depth > 0).any() else "no LiDAR returns")
    out = Path(args.out or f"{item['token']}.png")
    cameras = ShardDataset.cameras_of(root, ds.rows[index]["shard"])
    write_png(out, camera_sheet(item["images"].numpy(), depth, cameras))
    print(f"wrote {out}")
    return 0
