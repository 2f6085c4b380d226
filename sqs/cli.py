"""The `sqs` command line: one verb per job, each with --help.

    sqs synth  --out DIR [--scenes N] [--samples-per-scene M] [--seed S] [--image-size HxW] [--sweeps]
               [--world classic|varied]
    sqs ingest --source DIR --format nuscenes|mmdet3d|mcap --out DIR [--image-size HxW] [--shard-size N]
               [--sweeps] [--image-codec jpeg|lossless] [--jpeg-quality Q] ...
    sqs run    PIPELINE.toml [--root DIR|URI] [--set stage.key=value ...] [--only STAGE] [--force STAGE]
    sqs stage  NAME -p PIPELINE.toml [--root DIR|URI] [--set ...]
    sqs status PIPELINE.toml [--root DIR|URI] [--set ...]
    sqs verify PIPELINE.toml [--root DIR|URI] [--set ...] [--deep]
    sqs graph  PIPELINE.toml [--root DIR|URI] [--set ...] [--format mermaid|dot]
    sqs config PIPELINE.toml STAGE [--set ...]
    sqs convert-mcap --source DIR --out DIR [--version V]
    sqs export-mcap RUN_STAGE_DIR --out FILE.mcap
    sqs export-weights PRETRAIN_DIR --out FILE.pth [--key-prefix img_]
    sqs inspect DATASET_DIR [--sample INDEX|TOKEN] [--out FILE.png]

Exit status: 0 success, 2 bad usage (arguments, a pipeline file or an override that is wrong), 1 failure (the
message names the failing stage, sample or file), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM: `ray job
stop`, a pod eviction; handled like Ctrl-C, the event log is finished and uploaded).
"""

import argparse
import json
import math
import shutil
import signal
import sys


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds like Ctrl-C."""


_TERMINATED = []  # set by the handler: Ray may re-raise the handler's exception as a plain KeyboardInterrupt


def _on_sigterm(signum, frame):
    _TERMINATED.append(signum)
    raise Terminated()


def image_size(text: str) -> tuple[int, int]:
    """`HxW`, e.g. 256x704."""
    h, sep, w = text.lower().partition("x")
    if not sep or not h.isdigit() or not w.isdigit() or int(h) <= 0 or int(w) <= 0:
        raise argparse.ArgumentTypeError(f"expected HxW in pixels, e.g. 256x704, got {text!r}")
    return int(h), int(w)


def positive_int(text: str) -> int:
    if not text.isdigit() or int(text) <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(text)


def jpeg_quality(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 100:
        raise argparse.ArgumentTypeError(f"expected a JPEG quality 1-100, got {text!r}")
    return int(text)


def lock_timeout(text: str) -> float:
    """Seconds, finite and > 0: with 0 a second run takes over a live lock at once, with NaN or infinity a dead
    run's lock is never taken over (sqs.pipeline.lock.check_timeout says the same to callers in Python)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds > 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sqs", description="SQS pre-training and fine-tuning as a DAG on Ray.")
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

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
                   help="store every camera frame (keyframes and nuScenes sweeps) once, in per-scene frame stores")
    p.add_argument("--image-codec", choices=["jpeg", "lossless"], default="jpeg",
                   help="shard and frame-store images: JPEG-coded (default) or lossless pixels")
    p.add_argument("--jpeg-quality", type=jpeg_quality, default=None,
                   help="quality of re-encoded JPEGs, 1-100 (default: the measured choice, docs/storage.md)")
    p.set_defaults(func=cmd_ingest)

    p = verbs.add_parser("convert-mcap", help="nuScenes-layout dataset -> one MCAP per scene",
                         description="Write each scene's keyframes as an MCAP file in the layout of foxglove's "
                                     "nuScenes converter (protobuf foxglove.* messages), plus splits.json.")
    p.add_argument("--source", required=True, help="nuScenes-layout dataset root (real or `sqs synth`)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--version", default=None, help="table folder, e.g. v1.0-mini (default: the only one)")
    p.set_defaults(func=cmd_convert_mcap)

    p = verbs.add_parser("export-mcap", help="a stage's results -> one MCAP for Foxglove",
                         description="Write what a stage folder holds (now: an ingest output's images, LiDAR "
                                     "depth, boxes, occupancy and frames) as one MCAP file, scene after scene.")
    p.add_argument("stage_dir", metavar="RUN_STAGE_DIR", help="<run root>/<stage>/<key>/, or an ingest --out folder")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="output file")
    p.set_defaults(func=cmd_export_mcap)

    p = verbs.add_parser("export-weights", help="pre-trained backbone + FPN -> an mmdetection checkpoint",
                         description="Write a pretrain stage's image backbone and FPN as an mmdetection checkpoint "
                                     "({'meta', 'state_dict'} with backbone.* / neck.* under mmdet's ResNet and FPN "
                                     "names), for GaussianFormer's or SparseBEV's load_from.")
    p.add_argument("pretrain_dir", metavar="PRETRAIN_DIR", help="<run root>/pretrain/<key>/ (model.pt, config.json)")
    p.add_argument("--out", required=True, metavar="FILE.pth", help="output file")
    p.add_argument("--key-prefix", default="", choices=("", "img_"),
                   help="'' (default): backbone.* / neck.*, a detector's keys; 'img_': img_backbone.* / img_neck.*, "
                        "GaussianFormer's and SparseBEV's model keys for a plain load_from")
    p.set_defaults(func=cmd_export_weights)

    def pipeline_options(p, positional: bool):
        if positional:
            p.add_argument("pipeline", metavar="PIPELINE.toml", help="pipeline file")
        else:
            p.add_argument("-p", "--pipeline", required=True, metavar="PIPELINE.toml", help="pipeline file")
        p.add_argument("--root", default=None, metavar="DIR|URI", help="run root (default: the file's `root`)")
        p.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE",
                       help="override a stage parameter (TOML value); repeatable")

    p = verbs.add_parser("run", help="run a pipeline on Ray",
                         description="Run the pipeline's stages as Ray tasks; finished stages are cache hits.")
    pipeline_options(p, positional=True)
    p.add_argument("--only", action="append", default=[], metavar="STAGE",
                   help="run only this stage and what it needs; repeatable")
    p.add_argument("--force", action="append", default=[], metavar="STAGE",
                   help="recompute this stage and everything downstream of it; repeatable")
    p.add_argument("--lock-timeout", type=lock_timeout, default=120.0, metavar="SECONDS",
                   help="take over a stage lock whose heartbeat is older than this (120)")
    p.set_defaults(func=cmd_run)

    p = verbs.add_parser("capacity", help="check a cluster's resources against a pipeline's asks",
                         description="Compare what the pipeline (with these run options) asks, stage tasks and "
                                     "Ray Train workers, with the live nodes of the cluster at --address, or "
                                     "with the most nodes an autoscaling cluster file can start. Exit 0 when "
                                     "everything fits, 3 when the cluster refuses the auth token, 4 when "
                                     "something does not fit (each missing ask is named). cluster/submit.sh "
                                     "runs it before submitting.")
    pipeline_options(p, positional=True)
    p.add_argument("--address", default=None, metavar="URL", help="the cluster's dashboard (http://HOST:8265)")
    p.add_argument("--cluster-file", default=None, metavar="FILE",
                   help="cluster/aws.yaml or cluster/raycluster.yaml: check against the most nodes it can start")
    p.add_argument("--only", action="append", default=[], metavar="STAGE", help="as for run")
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="as for run (not used)")
    p.add_argument("--lock-timeout", type=lock_timeout, default=120.0, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_capacity)

    p = verbs.add_parser("stage", help="run one stage locally, in this process",
                         description="Run one stage in this process (no Ray task for it) on its cached inputs, "
                                     "computing missing inputs first. The stage always runs.")
    p.add_argument("name", metavar="NAME", help="stage name, or node id such as finetune[sqs]")
    pipeline_options(p, positional=False)
    p.set_defaults(func=cmd_stage)

    p = verbs.add_parser("status", help="done / cached / stale (why) / corrupt / missing per stage",
                         description="Show, per stage, whether its output for the current code, data, parameters "
                                     "and inputs exists and passes its manifest's file list and sizes, and why a "
                                     "stale stage is stale (code, params, input, data).")
    pipeline_options(p, positional=True)
    p.set_defaults(func=cmd_status)

    p = verbs.add_parser("verify", help="check every published output against its manifest",
                         description="Check each stage's output for the current key against its manifest: the "
                                     "file list and sizes, and with --deep every file's SHA-256. Exit 1 naming "
                                     "each stage and file that is missing or altered.")
    pipeline_options(p, positional=True)
    p.add_argument("--deep", action="store_true", help="hash every file (reads all outputs)")
    p.set_defaults(func=cmd_verify)

    p = verbs.add_parser("graph", help="print the resolved DAG with each stage's state",
                         description="Print the pipeline's resolved stage graph (variants expanded), each node "
                                     "with its state, as Mermaid (default) or Graphviz dot.")
    pipeline_options(p, positional=True)
    p.add_argument("--format", choices=["mermaid", "dot"], default="mermaid")
    p.set_defaults(func=cmd_graph)

    p = verbs.add_parser("config", help="a stage's resolved parameters and where each came from",
                         description="Print every parameter of a stage (each branch of it) as the stage will run "
                                     "with it, and its source: the class default, the named preset, the "
                                     "pipeline file, or --set.")
    pipeline_options(p, positional=True)
    p.add_argument("stage", metavar="STAGE", help="stage name, or node id such as finetune_occupancy[sqs]")
    p.set_defaults(func=cmd_config)

    p = verbs.add_parser("inspect", help="summarise an ingest output and draw one sample",
                         description="Print what an ingest output folder holds (samples per split, shards, "
                                     "quarantined inputs, LiDAR coverage) and write a picture of one sample: "
                                     "each camera beside its projected LiDAR depth.")
    p.add_argument("dataset", metavar="DATASET_DIR", help="an ingest output folder (with samples.parquet)")
    p.add_argument("--sample", default="0", help="row index or sample token (0)")
    p.add_argument("--out", default=None, metavar="FILE.png", help="where to write the picture")
    p.set_defaults(func=cmd_inspect)
    return parser


def main(argv=None, stages=None) -> int:
    """Entry point of the `sqs` script. `stages` replaces sqs.pipeline.stages.STAGES (tests pass toy stages)."""
    args = build_parser().parse_args(argv)  # exits 2 on bad usage
    from sqs.pipeline.executor import StageFailed
    from sqs.pipeline.graph import PipelineError

    try:
        return args.func(args, stages)
    except PipelineError as e:
        print(f"sqs {args.verb}: {e}", file=sys.stderr)
        return 2
    except StageFailed as e:
        print(f"sqs {args.verb}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        terminated = isinstance(e, Terminated) or bool(_TERMINATED)
        how = "terminated" if terminated else "interrupted"
        print(f"sqs {args.verb}: {how}; finished stages are cached, rerun to resume", file=sys.stderr)
        return 143 if terminated else 130
    except Exception as e:  # synth/ingest errors name their file or sample
        print(f"sqs {args.verb}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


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
        _init_ray()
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


def cmd_convert_mcap(args, stages=None) -> int:
    from sqs.data.mcap_convert import convert_dataset

    summary = convert_dataset(args.source, args.out, version=args.version)
    print(f"convert-mcap: {summary['keyframes']} keyframes in {summary['recordings']} recordings in "
          f"{summary['seconds']:.1f} s -> {args.out} ({', '.join(summary['messages'])})")
    return 0


def cmd_export_mcap(args, stages=None) -> int:
    from sqs.data.mcap_export import export_mcap

    summary = export_mcap(args.stage_dir, args.out)
    topics = len(summary["messages"])
    print(f"export-mcap: {summary['samples']} samples of {summary['scenes']} scenes, "
          f"{sum(summary['messages'].values())} messages on {topics} topics -> {args.out}")
    return 0


def cmd_export_weights(args, stages=None) -> int:
    from sqs.infer.export_weights import export_pretrained

    meta = export_pretrained(args.pretrain_dir, args.out, args.key_prefix)
    b, n = meta["backbone"], meta["neck"]
    print(f"export-weights: ResNet-{b['depth']} ({b['style']}, DCN {b['stage_with_dcn']}) + FPN "
          f"{n['out_channels']} x {n['num_outs']} levels -> {args.out}")
    return 0


def cmd_run(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.executor import plan, run_pipeline
    from sqs.pipeline.graph import load

    graph = load(args.pipeline, args.set, stages, root=args.root)
    store = Store.from_uri(graph.root)
    graph.select(args.only + args.force)  # a wrong stage name is bad usage, before Ray starts
    if None in plan(graph, store, args.only, args.force).values():  # a run of cache hits needs no Ray
        _init_ray()
    signal.signal(signal.SIGTERM, _on_sigterm)
    result = run_pipeline(graph, store, stages=stages, only=args.only, force=args.force,
                          lock_timeout_s=args.lock_timeout)
    ran = [n for n, s in result.states.items() if s == "finished"]
    print(f"{graph.name}: {len(ran)} stage(s) computed, {len(result.states) - len(ran)} cached; "
          f"outputs in {store.uri}; events: {result.events}")
    return 0


def cmd_capacity(args, stages=None) -> int:
    from sqs.pipeline.capacity import check, file_nodes, live_nodes
    from sqs.pipeline.graph import PipelineError, load

    if not args.address and not args.cluster_file:
        raise PipelineError("capacity: give --address URL (a running cluster) or --cluster-file FILE")
    graph = load(args.pipeline, args.set, stages, root=args.root)
    graph.select(args.only)
    if args.cluster_file:
        nodes, where = file_nodes(args.cluster_file), f"the most {args.cluster_file} can start"
    else:
        try:
            nodes, where = live_nodes(args.address), f"the live nodes of {args.address}"
        except Exception as e:  # noqa: BLE001 - Ray's errors for a refused token vary by path
            if "authenticat" in f"{type(e).__name__} {e}".lower():
                print(f"sqs capacity: the cluster at {args.address} refused the auth token: {AUTH_HELP}",
                      file=sys.stderr)
                return 3
            raise RuntimeError(f"cannot read the resources of the cluster at {args.address}: {e}") from e
        if not nodes:
            raise RuntimeError(f"the cluster at {args.address} reports no live node yet (still starting?)")
    lines = check(graph, nodes, args.only)
    if lines:
        print(f"sqs capacity: {graph.name} asks more than {where} ({len(nodes)} nodes) hold:", file=sys.stderr)
        for line in lines:
            print(f"  {line}", file=sys.stderr)
        if not args.cluster_file:
            print("  (a cluster that autoscales from fewer workers: check with --cluster-file FILE instead)",
                  file=sys.stderr)
        return 4
    print(f"{graph.name}: fits {where} ({len(nodes)} nodes)")
    return 0


AUTH_HELP = ("send the head's token: run `ray get-auth-token` on the head and put it in RAY_AUTH_TOKEN, in a file "
             "named by RAY_AUTH_TOKEN_PATH, or in ~/.ray/auth_token (KubeRay: --k8s-secret NAME)")


def cmd_stage(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.executor import run_local
    from sqs.pipeline.graph import PipelineError, load

    graph = load(args.pipeline, args.set, stages, root=args.root)
    chosen = graph.select([args.name])
    if len(chosen) > 1:
        raise PipelineError(f"{args.pipeline}: stage {args.name!r} has branches {', '.join(chosen)}: name one")
    store = Store.from_uri(graph.root)
    signal.signal(signal.SIGTERM, _on_sigterm)
    manifest = run_local(graph, chosen[0], store, stages=stages)
    print(f"{chosen[0]}: finished in {manifest['timings']['seconds']:.1f} s -> "
          f"{store.location(manifest['stage'], manifest['key'])}")
    print(json.dumps(manifest["metrics"], indent=2, default=str))
    return 0


def cmd_status(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.graph import load
    from sqs.pipeline.status import format_status, pipeline_status

    graph = load(args.pipeline, args.set, stages, root=args.root)
    store = Store.from_uri(graph.root)
    print(f"{graph.name} in {store.uri}")
    run_id, rows = pipeline_status(graph, store)
    print(format_status(rows, run_id))
    return 0


def cmd_verify(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.graph import load
    from sqs.pipeline.verify import ManifestUnreadable, deep_problems, quick_problems

    graph = load(args.pipeline, args.set, stages, root=args.root)
    store = Store.from_uri(graph.root)
    check = deep_problems if args.deep else quick_problems
    bad = checked = 0
    for node in graph.nodes.values():
        try:
            manifest = store.manifest(node.stage, node.key)
        except ManifestUnreadable as e:
            checked, bad = checked + 1, bad + 1
            print(f"{node.id}: corrupt ({e})")
            continue
        if manifest is None:
            print(f"{node.id}: not computed ({store.location(node.stage, node.key)})")
            continue
        checked += 1
        problems = check(store.fs, store.path(node.stage, node.key), manifest)
        bad += bool(problems)
        where = store.location(node.stage, node.key)
        print(f"{node.id}: ok ({where})" if not problems else
              "\n".join(f"{node.id}: {where}/{problem}" for problem in problems))
    depth = "every checksum" if args.deep else "file lists and sizes"
    print(f"{graph.name}: {checked - bad} of {checked} computed stage(s) verify ({depth})"
          + (f"; {bad} corrupt: `sqs run` recomputes them" if bad else ""), file=sys.stderr)
    return 1 if bad else 0


def cmd_graph(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.diagram import dot, mermaid
    from sqs.pipeline.graph import load
    from sqs.pipeline.status import pipeline_status

    graph = load(args.pipeline, args.set, stages, root=args.root)
    rows = pipeline_status(graph, Store.from_uri(graph.root))[1]
    print(mermaid(graph, rows) if args.format == "mermaid" else dot(graph, rows), end="")
    return 0


def cmd_config(args, stages=None) -> int:
    import tomllib
    from pathlib import Path

    from sqs.pipeline.graph import apply_override, load

    if stages is None:
        from sqs.pipeline.stages import STAGES as stages
    graph = load(args.pipeline, args.set, stages, root=args.root)
    raw = tomllib.loads(Path(args.pipeline).read_text())
    sets = {"stages": {name: {} for name in raw.get("stages", {})}}
    for text in args.set:
        apply_override(sets, text, args.pipeline)
    for node_id in graph.select([args.stage]):
        node = graph.nodes[node_id]
        table = raw["stages"][node.stage]
        label = node.variant.get(node.stage)
        sources = [("--set", _dotted(sets["stages"][node.stage])),
                   (f"pipeline file, variant {label}", _dotted(table.get("variant", {}).get(label, {}))),
                   ("pipeline file", _dotted({k: v for k, v in table.items() if k not in ("variant", "variants")}))]
        print(f"[{node_id}]  kind {node.kind}, key {node.key}")
        for key, value in _dotted(node.params).items():
            source = next((name for name, keys in sources if key in keys), None)
            if source is None:
                preset = _from_preset(stages[node.kind], node, key)
                source = f"preset {node.params['preset']}" if preset else "default"
            print(f"  {key} = {json.dumps(value, default=str)}    ({source})")
    return 0


def _dotted(table: dict, prefix: str = "") -> dict:
    """Nested tables -> {"a.b.c": value}."""
    out = {}
    for key, value in table.items():
        if isinstance(value, dict) and value:
            out.update(_dotted(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _from_preset(fn, node, key: str) -> bool:
    """Whether the stage function's parameter class leaves `key`'s top-level field to the named preset (a None
    default, sqs.train.recipe.resolve_preset)."""
    import dataclasses

    from sqs.pipeline.graph import params_type

    cls = params_type(fn)
    if cls is None or "preset" not in node.params:
        return False
    field = next((f for f in dataclasses.fields(cls) if f.name == key.split(".")[0]), None)
    return field is not None and field.default is None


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


def _init_ray() -> None:
    """Join the cluster a `ray job submit` or RAY_ADDRESS points at, else start a local Ray."""
    import logging

    import ray

    if not ray.is_initialized():
        # Stage output goes to each stage's log file; keeping it off the driver keeps the progress line readable.
        ray.init(log_to_driver=False, logging_level=logging.WARNING)


if __name__ == "__main__":
    sys.exit(main())
