"""`sqs run`, `sqs stage` and `sqs capacity`: the verbs that run stages (or check that they fit)."""

import argparse
import json
import signal
import sys

from sqs.cli.common import init_ray, on_sigterm, pipeline_options, positive_seconds, ray_noise_into
from sqs.progress import EVERY_S


def add_parsers(verbs) -> None:
    p = verbs.add_parser("run", help="run a pipeline on Ray",
                         description="Run the pipeline's stages as Ray tasks; finished stages are cache hits.")
    pipeline_options(p, positional=True)
    p.add_argument("--only", action="append", default=[], metavar="STAGE",
                   help="run only this stage and what it needs; repeatable")
    p.add_argument("--force", action="append", default=[], metavar="STAGE",
                   help="recompute this stage and everything downstream of it; repeatable")
    p.add_argument("--lock-timeout", type=positive_seconds, default=120.0, metavar="SECONDS",
                   help="take over a stage lock whose heartbeat is older than this (120)")
    progress_option(p)
    shown = p.add_mutually_exclusive_group()
    shown.add_argument("--quiet", action="store_true", help="no progress line and no summary; errors only")
    shown.add_argument("--json", action="store_true",
                       help="the run's events on stdout, one JSON object a line (as in events.jsonl), then one "
                            "object with the run's id, the stages computed and cached, the root and the event log")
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
    p.add_argument("--lock-timeout", type=positive_seconds, default=120.0, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_capacity)

    p = verbs.add_parser("stage", help="run one stage locally, in this process",
                         description="Run one stage in this process (no Ray task for it) on its cached inputs, "
                                     "computing missing inputs first. The stage always runs.")
    p.add_argument("name", metavar="NAME", help="stage name, or node id such as finetune[sqs]")
    pipeline_options(p, positional=False)
    progress_option(p)
    p.set_defaults(func=cmd_stage)


def progress_option(p) -> None:
    p.add_argument("--progress-every", type=positive_seconds, default=EVERY_S, metavar="SECONDS",
                   help=f"a long stage reports how far it has come at most this often ({EVERY_S:g})")


def cmd_run(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.executor import new_run_id, plan, run_pipeline
    from sqs.pipeline.graph import load

    graph = load(args.pipeline, args.set, stages, root=args.root)
    store = Store.from_uri(graph.root)
    graph.select(args.only + args.force)  # a wrong stage name is bad usage, before Ray starts
    run_id = new_run_id(graph.name)
    ray_log = store.local_run_dir(run_id) / "logs" / "ray.log"
    display = "quiet" if args.quiet else "json" if args.json else "line"
    try:
        with ray_noise_into(ray_log):
            if None in plan(graph, store, args.only, args.force).values():  # a run of cache hits needs no Ray
                init_ray()
            signal.signal(signal.SIGTERM, on_sigterm)
            result = run_pipeline(graph, store, stages=stages, only=args.only, force=args.force,
                                  lock_timeout_s=args.lock_timeout, progress_every_s=args.progress_every,
                                  display=display, run_id=run_id)
    finally:
        if ray_log.is_file() and ray_log.stat().st_size:  # kept beside the stage logs
            store.upload(ray_log, store.run_path(run_id, "logs", ray_log.name))
    ran = [n for n, s in result.states.items() if s == "finished"]
    if args.json:
        print(json.dumps({"run": result.run_id, "computed": ran, "cached": [n for n in result.states if n not in ran],
                          "root": store.uri, "events": result.events}))
    elif not args.quiet:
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
    signal.signal(signal.SIGTERM, on_sigterm)
    manifest = run_local(graph, chosen[0], store, stages=stages, progress_every_s=args.progress_every)
    print(f"{chosen[0]}: finished in {manifest['timings']['seconds']:.1f} s -> "
          f"{store.location(manifest['stage'], manifest['key'])}")
    print(json.dumps(manifest["metrics"], indent=2, default=str))
    return 0
