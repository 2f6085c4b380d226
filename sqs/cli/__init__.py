"""The `sqs` command line: one verb per job, each with --help.

    sqs synth  --out DIR [--scenes N] [--samples-per-scene M] [--seed S] [--image-size HxW] [--sweeps]
               [--world classic|varied]
    sqs ingest --source DIR --format nuscenes|mmdet3d|mcap --out DIR [--image-size HxW] [--shard-size N]
               [--sweeps] [--image-codec jpeg|lossless] [--jpeg-quality Q] ...
    sqs run    PIPELINE.toml [--root DIR|URI] [--set stage.key=value ...] [--only STAGE] [--force STAGE]
               [--quiet | --json] [--progress-every SECONDS]
    sqs stage  NAME -p PIPELINE.toml [--root DIR|URI] [--set ...] [--progress-every SECONDS]
    sqs status PIPELINE.toml [--root DIR|URI] [--set ...] [--json]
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

One module per group of verbs, each with its parsers beside its code: dataset.py (synth, ingest, inspect),
exports.py (convert-mcap, export-mcap, export-weights), run.py (run, stage, capacity), status.py (status,
verify, graph, config); common.py holds what they share.
"""

import argparse
import sys

from sqs.cli import dataset, exports, run, status
from sqs.cli.common import TERMINATED, Terminated

GROUPS = (dataset, exports, run, status)  # in the order `sqs --help` lists them


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sqs", description="SQS pre-training and fine-tuning as a DAG on Ray.")
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for group in GROUPS:
        group.add_parsers(verbs)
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
        terminated = isinstance(e, Terminated) or bool(TERMINATED)
        how = "terminated" if terminated else "interrupted"
        print(f"sqs {args.verb}: {how}; finished stages are cached, rerun to resume", file=sys.stderr)
        return 143 if terminated else 130
    except Exception as e:  # synth/ingest errors name their file or sample
        print(f"sqs {args.verb}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
