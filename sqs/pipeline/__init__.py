"""The stage graph, the content-keyed cache and the Ray executor (docs/pipeline.md: what a cached output promises).

Read in this order:
    stages.py       the stage functions and STAGES, the map from `kind` names to them
    context.py      StageContext: what a stage function sees;  outputs.py: the typed inputs it takes
    signature.py    a stage's parameter class and inputs, checked against a pipeline file
    graph.py        a pipeline file -> the Graph of Nodes (variants expanded, parameters resolved, keys computed)
    fingerprint.py  the code and data fingerprints in every key
    resources.py    task and Ray Train resources (tables become dataclasses, checked, in sqs/config.py)
    cache.py        keys, the Store (a local or URI run root), manifests, publishing outputs
    verify.py       outputs against their manifests;  lock.py: one writer per key
    runner.py       run one stage here and now
    executor.py     run a Graph on Ray (run_pipeline), or one stage in this process (run_local)
    events.py       the JSONL event log and the one-line progress;  status.py: done / stale (why) / corrupt per stage
    diagram.py      the graph with its states as Mermaid or dot (`sqs graph`)
"""
