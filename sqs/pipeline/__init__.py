"""The stage graph, the content-keyed cache and the Ray executor.

Read in this order:
    stages.py     the stage functions and STAGES, the map from `kind` names to them
    context.py    StageContext: what a stage function sees
    graph.py      a pipeline file -> the Graph of Nodes (variants expanded, parameters resolved, keys computed)
    config.py     TOML tables -> dataclasses, errors naming the field;  resources.py: task and Ray Train resources
    cache.py      keys, the Store (a local or URI run root), manifests, publishing outputs
    runner.py     run one stage here and now
    executor.py   run a Graph on Ray (run_pipeline), or one stage in this process (run_local)
    events.py     the JSONL event log and the one-line progress;  status.py: done / cached / stale per stage
"""
