"""The report: pipelines/demo.toml shrunk to seconds runs end to end and its report has every section; the
data-efficiency figure from rows at several label fractions; a pipeline without some branches still reports."""

import os
import re
from pathlib import Path

from sqs.eval.report import (FIGURES, Row, data_efficiency_section, per_class_section, results_section, to_html,
                              to_markdown)
from sqs.pipeline.cache import Store
from sqs.pipeline.executor import run_pipeline
from sqs.pipeline.graph import load

REPO = Path(__file__).resolve().parents[1]

# The demo's graph at the smoke pipeline's sizes: two one-keyframe scenes (one train, one val), 64 x 176 shards,
# a few hundred Gaussians, two steps per training stage, the tiny detector (32 wide like this pre-training).
REDUCED = [
    "synth.scenes=2", "synth.samples_per_scene=1", "synth.image_size=[90, 160]",
    "ingest.image_size=[64, 176]",
    "pretrain.steps=2", "pretrain.checkpoint_every=2", "pretrain.preview_every=1", "pretrain.warmup_steps=1",
    "pretrain.input_size=[64, 176]", "pretrain.train.num_workers=1",
    "pretrain.model={ num_gaussians = 200, embed_dims = 32, ffn_dims = 64, image_size = [64, 176] }",
    "pretrain.loss={ render_size = [16, 44] }",
    "finetune_occupancy.steps=2", "finetune_occupancy.warmup_steps=1", "finetune_occupancy.checkpoint_every=2",
    "finetune_occupancy.input_size=[64, 176]", "finetune_occupancy.train.cpus_per_worker=0.5",
    "finetune_occupancy.model={ num_gaussians = 100, embed_dims = 32, ffn_dims = 64 }",
    "finetune_occupancy.interaction={ k = 4, num_heads = 4 }",
    "evaluate_occupancy.resources.num_cpus=0.5",
    'finetune_detection.preset="tiny"', "finetune_detection.model={}", "finetune_detection.steps=2",
    "finetune_detection.warmup_steps=0", "finetune_detection.checkpoint_every=2",
    "finetune_detection.train.cpus_per_worker=0.5",
    "evaluate_detection.resources.num_cpus=0.5",
]  # fmt: skip
SECTIONS = ["## Stage graph", "## Stages", "## Pre-training", "### Render previews", "## Results", "## Floors",
            "## Fine-tuning curves", "## Per-class occupancy IoU", "## Data efficiency"]


def test_reduced_demo_runs_end_to_end_and_its_report_has_every_section(ray_session, tmp_path):
    graph = load(REPO / "pipelines" / "demo.toml", REDUCED, root=str(tmp_path / "runs"))
    store = Store.from_uri(graph.root)
    result = run_pipeline(graph, store, stream=open(os.devnull, "w"))
    assert set(result.states.values()) == {"finished"} and "report" in result.states

    root = tmp_path / "runs"
    out = root / "report" / graph.nodes["report"].key
    for folder in (out, root):  # the stage output and the copy at the run root
        md = (folder / "report.md").read_text()
        assert all(s in md for s in SECTIONS), [s for s in SECTIONS if s not in md]
        for image in re.findall(r"\]\((" + FIGURES + r"/[^)]+)\)", md):  # every figure it names is beside it
            assert (folder / image).is_file(), image
        html = (folder / "report.html").read_text()
        assert "<h2>Results</h2>" in html and "data:image/png;base64," in html and "src='_report" not in html
    assert (root / FIGURES / "pretrain_curves.png").is_file()
    assert any(p.name.startswith("preview_") for p in (root / FIGURES).iterdir())

    # Every stage with its key and whether this run computed it; both tasks and both branches in the results.
    for node in graph.nodes.values():
        if node.id != "report":
            assert f"`{node.id}` | {node.kind} | `{node.key}` | computed in this run" in md
    results = md.split("## Results")[1].split("## Per-class")[0]
    assert "| scratch | scratch | - | 100 % | 0 |" in results and "| sqs | sqs | both, 2 steps | 100 % | 0 |" in results
    assert all(h in results for h in ("IoU", "mIoU", "NDS", "mAP", "ΔmIoU", "ΔNDS"))
    floors = md.split("## Floors")[1].split("## Fine-tuning curves")[0]
    assert "### Occupancy against its floors" in floors and "### Detection against its floors" in floors
    assert floors.count("| 0.00 / 0.00 |") >= 2  # predicting nothing: NDS and mAP 0, in both detection rows
    per_class = md.split("## Per-class occupancy IoU")[1].split("## Data efficiency")[0]
    assert "| car |" in per_class and "`evaluate_occupancy[sqs]`" in per_class
    assert "Absent: this pipeline ran only 100 % of the labels" in md
    # The stage graph: every node upstream of the report, computed in this run, with the graph's edges.
    assert (root / FIGURES / "stages.png").stat().st_size > 1000
    chart = md.split("```mermaid")[1].split("```")[0]
    upstream = [n for n in graph.nodes if n != "report"]
    assert all(f'["{n}<br/>computed"]' in chart for n in upstream)
    assert chart.count(" --> ") == sum(len(graph.nodes[n].inputs) for n in upstream)
    manifest = result.manifests["report"]
    assert manifest["metrics"]["occupancy_branches"] == 2 and manifest["metrics"]["detection_branches"] == 2

    # A second run is all cache hits, the report included.
    again = run_pipeline(graph, store, stream=open(os.devnull, "w"))
    assert set(again.states.values()) == {"cached"}


def test_lineage_links_outputs_by_key_and_says_what_this_run_computed():
    from sqs.pipeline.flowchart import lineage

    manifests = {
        "ingest": {"stage": "ingest", "key": "k1", "run": "old", "inputs": {}},
        "pretrain": {"stage": "pretrain", "key": "k2", "run": "r", "inputs": {"ingest": "k1"}},
        "evaluate[sqs]": {"stage": "evaluate", "key": "k3", "run": "r", "inputs": {"pretrain": "k2", "ingest": "k1"}},
    }
    events = [{"run": "r", "event": "run_started"}, {"run": "r", "event": "cached", "node": "ingest"},
              {"run": "r", "event": "finished", "node": "pretrain"}]
    got = lineage(manifests, events)
    assert got["nodes"] == {"ingest": "cached", "pretrain": "computed", "evaluate[sqs]": "computed"}
    assert sorted(got["edges"]) == [("ingest", "evaluate[sqs]"), ("ingest", "pretrain"), ("pretrain", "evaluate[sqs]")]
    assert 'n2["evaluate[sqs]<br/>computed"]' in got["mermaid"] and "n0 --> n1" in got["mermaid"]


def test_an_absent_class_prints_as_a_dash_and_present_class_miou_leads():
    # car labelled (IoU 40), trailer labelled nowhere (the convention's 100): mIoU (40 + 100) / 2 = 70 here,
    # mIoU-present 40, and the results lead with mIoU-present where a class is absent.
    metrics = {"iou": 50.0, "miou": 70.0, "miou_present": 40.0, "per_class": {"car": 40.0, "trailer": 100.0},
               "absent": ["trailer"]}
    rows = [Row(mode="scratch", objective="-", fraction=1.0, seed=0, node="evaluate_occupancy[scratch]",
                label="scratch", metrics=metrics)]
    per_class = to_markdown(per_class_section(rows))
    assert "| trailer | — |" in per_class and "| car | 40.00 |" in per_class and "100.00" not in per_class
    assert per_class.index("**mIoU-present** | 40.00") < per_class.index("**mIoU** | 70.00")
    results = to_markdown(results_section(rows, []))
    assert "| IoU | ΔIoU | mIoU-present | ΔmIoU-present | mIoU | ΔmIoU |" in results
    assert "| 50.00 |  | 40.00 |  | 70.00 |  |" in results and "(trailer)" in results
    # Every class present: the convention's mIoU leads and the per-class table has no dash.
    metrics.update(absent=[], per_class={"car": 40.0}, miou=40.0)
    assert "| IoU | ΔIoU | mIoU | ΔmIoU | mIoU-present |" in to_markdown(results_section(rows, []))
    assert "—" not in to_markdown(per_class_section(rows))


def _row(mode, fraction, miou, seed=0):
    return Row(mode=mode, objective="-" if mode == "scratch" else "both, 120 steps", fraction=fraction, seed=seed,
               node=f"evaluate_occupancy[{mode}-{fraction}]", label=mode,
               metrics={"iou": 2 * miou, "miou": miou, "per_class": {"car": miou}})


def test_data_efficiency_plot_and_deltas_over_scratch_at_the_same_fraction(tmp_path):
    rows = [_row(mode, f, m + s) for s in (0, 1) for mode, f, m in
            [("scratch", 0.1, 5.0), ("sqs", 0.1, 8.0), ("scratch", 1.0, 10.0), ("sqs", 1.0, 11.0)]]
    for i, r in enumerate(rows):
        r.seed = i // 4
    (tmp_path / FIGURES).mkdir()
    blocks = data_efficiency_section(rows, tmp_path)
    assert (tmp_path / FIGURES / "data_efficiency.png").stat().st_size > 1000
    assert any(b[0] == "img" for b in blocks)
    md = to_markdown(results_section(rows, []))
    assert "| sqs | sqs | both, 120 steps | 10 % | 0 | 16.00 | +6.00 | 8.00 | +3.00 |" in md  # minus scratch at 10 %
    # two seeds, mIoU 8 and 9: mean 8.5, sd 0.7071, t(0.975, 1) = 12.706, half-width 12.706 * 0.7071 / sqrt 2 = 6.35
    assert "| sqs | sqs | both, 120 steps | 10 % | 2 | 17.00 ± 12.71 | 8.50 ± 6.35 |  |" in md
    # SQS - scratch is +3 mIoU on both seeds: zero spread, so the interval is +3.00 ± 0.00 and excludes 0
    assert "| sqs − scratch | 10 % | 2 | +6.00 ± 0.00 | +3.00 ± 0.00 |  | IoU, mIoU |" in md
    assert "no detection branches" in md
    html = to_html(blocks, tmp_path, "t")
    assert "data:image/png;base64," in html


def test_intervals_and_paired_differences_over_seeds():
    from sqs.eval.seed_statistics import paired_difference, t_interval

    got = t_interval([1.0, 2.0, 6.0])  # mean 3, sd sqrt(7), t(0.975, 2) = 4.3027
    assert got.n == 3 and got.mean == 3.0 and abs(got.half_width - 4.302653 * 7 ** 0.5 / 3 ** 0.5) < 1e-5
    assert not got.excludes_zero and t_interval([4.0]).half_width is None and t_interval([4.0]).format() == "4.00"
    diff = paired_difference({0: 5.0, 1: 7.0, 2: 9.0}, {0: 4.0, 1: 5.5, 2: 8.0, 3: 1.0})  # seed 3 has no pair
    assert diff.n == 3 and abs(diff.mean - 3.5 / 3) < 1e-12 and diff.excludes_zero
    assert paired_difference({0: 1.0}, {1: 1.0}) is None


def test_rows_d_and_e_are_compared_with_each_other_seed_by_seed():
    rows = []
    for seed, (scratch, d, e) in enumerate([(5.0, 6.0, 6.5), (5.2, 5.4, 6.6), (4.8, 6.3, 6.4)]):
        rows.append(_row("scratch", 1.0, scratch, seed))
        for miou, objective in ((d, "both, 120 steps"), (e, "both, 0 steps")):
            r = _row("queries", 1.0, miou, seed)
            r.objective, r.label = objective, "D" if objective.endswith("120 steps") else "E"
            rows.append(r)
    md = to_markdown(results_section(rows, []))
    # D - E per seed: -0.5, -1.2, -0.1; mean -0.6, sd 0.5568, half-width 4.3027 * 0.5568 / sqrt 3 = 1.38
    assert "| D − E | 100 % | 3 | -1.20 ± 2.77 | -0.60 ± 1.38 |  | none |" in md
    assert "| D − scratch | 100 % | 3 |" in md and "| E − scratch | 100 % | 3 |" in md


def test_sections_say_what_is_absent():
    md = to_markdown(results_section([], []) + data_efficiency_section([], Path(".")))
    assert "Absent: the report's inputs have no evaluate_occupancy or evaluate_detection stages." in md
    assert "Absent: this pipeline ran no occupancy fine-tuning" in md


def test_finetune_curves_and_the_flattening_check_from_the_branches_metrics(tmp_path):
    """Per setting, the mean over seeds of the loss in the last fifth of the steps against the fifth before."""
    import json

    from sqs.eval.report import finetune_section

    class Folders:
        def local_dir(self, manifest):
            return tmp_path / manifest["key"]

    rows = []
    for seed, offset in ((0, 0.0), (1, 1.0)):  # loss = 11 - step (+ 1 for seed 1), steps 1..10
        (tmp_path / f"ft{seed}").mkdir()
        (tmp_path / f"ft{seed}" / "metrics.jsonl").write_text(
            "".join(json.dumps({"step": s, "loss": 11.0 - s + offset}) + "\n" for s in range(1, 11)))
        rows.append(Row("scratch", "-", 1.0, seed, label="scratch-100", finetune={"key": f"ft{seed}"}))
    rows.append(Row("sqs", "both, 4 steps", 1.0, 0, label="sqs-100"))  # no fine-tuning folder: left out
    (out := tmp_path / "out" / FIGURES).mkdir(parents=True)
    blocks = finetune_section({"occupancy": rows, "detection": []}, Folders(), out.parent)
    (table,) = [b for b in blocks if b[0] == "table"]
    # steps 7, 8: mean (4 + 3 + 5 + 4) / 4 = 4.0; steps 9, 10: (2 + 1 + 3 + 2) / 4 = 2.0; change -50 %
    assert table[2] == [["occupancy", "scratch", "-", "100 %", "2", "4.0000", "2.0000", "-50.0 %"]]
    assert (out / "finetune_curves.png").stat().st_size > 1000


def test_a_setting_run_under_seed_labels_is_named_without_the_seed():
    from sqs.eval.report import _setting_label

    assert _setting_label(["sqs-100-s0", "sqs-100-s1", "sqs-100-s2"]) == "sqs-100"
    assert _setting_label(["model-e-10-s0", "model-e-10-s1"]) == "model-e-10"
    assert _setting_label(["sqs-s0", "sqs-s1"]) == "sqs"
    assert _setting_label(["sqs", "sqs"]) == "sqs"  # the demo's seeds run under one label
