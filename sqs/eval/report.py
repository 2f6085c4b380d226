"""The run report: what ran, how pre-training went, and what the fine-tuned branches scored.

    write_report(inputs, store, run_id, out)   # out/report.md, out/report.html, out/_report/*.png

Everything comes from the run root: the report stage's input manifests, the manifests of their ancestors (read
from the store by the stage and key each manifest names as an input), the run's event log
(`<root>/_runs/<run>/events.jsonl`), and the upstream outputs (pretrain's metrics.jsonl and previews/). So the
report describes exactly the outputs its inputs were computed from, and the same code reports a local run and
one on a cluster with an s3:// root.

The document is built once as a list of blocks (headings, paragraphs, tables, images) and rendered twice
(sqs/eval/report_blocks.py): Markdown that references its figures by relative path, and a self-contained HTML
page with the figures inlined as base64 (it opens from anywhere, e-mail or artefact store included). A section whose inputs the pipeline does
not have (no detection branches, one label fraction, no pre-training) says so instead of failing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from sqs.eval import report_plots
from sqs.eval.report_blocks import FIGURES, to_html, to_markdown
from sqs.eval.seed_statistics import paired_difference, t_interval

MODES = ("scratch", "backbone", "queries", "sqs")  # the Table 3 order of the fine-tuning modes


ABSENT = "—"  # a per-class cell for a class no evaluated voxel is labelled with


@dataclass
class Row:
    """One fine-tuned branch's scores, identified by what distinguishes it from the others."""

    mode: str  # scratch | backbone | queries | sqs
    objective: str  # the pre-training its export came from, "both, 120 steps" ("-" for scratch)
    fraction: float  # label_fraction of the fine-tuning split
    seed: int
    node: str = ""  # the evaluate node id
    label: str = ""  # the fine-tuning branch's own variant label (a row of the pipeline's study)
    metrics: dict = field(default_factory=dict)
    finetune: dict | None = None  # the fine-tuning's manifest (its folder has metrics.jsonl)

    @property
    def setting(self) -> tuple:
        return (self.mode, self.objective, self.fraction)


def write_report(inputs: dict, store, run_id: str, out: Path, title: str = "", previews: int = 3,
                 events: list = (), lineage: dict | None = None) -> dict:
    """Write the report into `out` from the report stage's input manifests; return its summary metrics.

    `events` is the run's event log so far and `lineage` the graph the inputs were built from (nodes, edges and
    its Mermaid text, sqs.pipeline.diagram.lineage): the pipeline's side hands them in.
    """
    out = Path(out)
    (out / FIGURES).mkdir(parents=True, exist_ok=True)
    manifests = ancestry(inputs, store)
    events = list(events)
    occupancy = _rows(manifests, store, "evaluate_occupancy", "finetune_occupancy")
    detection = _rows(manifests, store, "evaluate_detection", "finetune_detection")
    pretrains = [m for m in manifests.values() if m["kind"] == "pretrain"]

    blocks = [("h1", title or f"Report of run {run_id}"),
              ("p", f"Written {time.strftime('%Y-%m-%d %H:%M:%S')} by the report stage of run `{run_id}`.")]
    blocks += graph_section(lineage, out)
    blocks += stages_section(manifests, events, run_id)
    blocks += pretrain_section(pretrains, store, out, previews)
    blocks += results_section(occupancy, detection)
    blocks += floors_section(occupancy, detection)
    blocks += finetune_section({"occupancy": occupancy, "detection": detection}, store, out)
    blocks += per_class_section(occupancy)
    blocks += data_efficiency_section(occupancy, out)

    (out / "report.md").write_text(to_markdown(blocks))
    (out / "report.html").write_text(to_html(blocks, out, title or f"sqs report {run_id}"))
    return {"stages": len(manifests), "occupancy_branches": len(occupancy), "detection_branches": len(detection),
            "pretrain_runs": len(pretrains), "figures": sorted(p.name for p in (out / FIGURES).iterdir())}


def publish_copy(out: Path, store) -> list[str]:
    """Copy report.md, report.html and the figures to the run root (`<root>/report.md`, ...): where a user looks
    first. A later report stage of any pipeline sharing the root replaces them; the stage output keeps its own."""
    written = []
    for path in sorted(p for p in Path(out).rglob("*") if p.is_file()):
        rel = path.relative_to(out).as_posix()
        if rel == "report.md" or rel == "report.html" or rel.startswith(FIGURES + "/"):
            store.upload(path, store.path(rel))
            written.append(store.path(rel))
    return written


# -- gathering ---------------------------------------------------------------------------------------------------


def ancestry(inputs: dict, store) -> dict:
    """node id -> manifest for the inputs and everything upstream of them, upstream first."""
    found = {}

    def visit(manifest):
        if manifest["node"] in found:
            return
        for name, key in manifest.get("inputs", {}).items():
            stage = name.split("[", 1)[0]  # gathered inputs are named by node id: "evaluate[sqs]"
            upstream = store.manifest(stage, key)
            if upstream is not None:
                visit(upstream)
        found[manifest["node"]] = manifest

    for manifest in inputs.values():
        visit(manifest)
    return found


def _upstream(manifest: dict, manifests: dict, kind: str) -> dict | None:
    """The nearest ancestor of `manifest` of `kind` (breadth first along the manifests' inputs)."""
    by_key = {(m["stage"], m["key"]): m for m in manifests.values()}
    todo = [manifest]
    while todo:
        m = todo.pop(0)
        for name, key in m.get("inputs", {}).items():
            up = by_key.get((name.split("[", 1)[0], key))
            if up is None:
                continue
            if up["kind"] == kind:
                return up
            todo.append(up)
    return None


def _rows(manifests: dict, store, eval_kind: str, finetune_kind: str) -> list[Row]:
    rows = []
    for m in manifests.values():
        if m["kind"] != eval_kind:
            continue
        ft = _upstream(m, manifests, finetune_kind) or {"params": {}, "metrics": {}, "variant": {}}
        params = ft["params"]
        mode = (ft["metrics"].get("mode") or ft["metrics"].get("variant") or params.get("mode") or params.get("variant")
                or ft["variant"].get(ft.get("stage", ""), "") or "scratch")
        pre = _upstream(ft, manifests, "pretrain") if mode != "scratch" else None
        # The objective and the length tell pre-training runs apart (an untrained export has the same objective).
        objective = f"{pre['params'].get('loss', {}).get('objective', 'both')}, {pre['params'].get('steps')} steps" \
            if pre else "-"
        rows.append(Row(mode=mode, objective=objective, fraction=float(params.get("label_fraction", 1.0) or 1.0),
                        seed=int(params.get("seed", 0) or 0), node=m["node"], metrics=m["metrics"],
                        label=ft["variant"].get(ft.get("stage", ""), "") or mode,
                        finetune=ft if "key" in ft else None))
    order = {mode: i for i, mode in enumerate(MODES)}
    rows.sort(key=lambda r: (-r.fraction, order.get(r.mode, len(MODES)), r.objective, r.seed))
    return rows


# -- sections ----------------------------------------------------------------------------------------------------


def graph_section(lineage: dict | None, out: Path) -> list:
    """The stages the results were built from, as a picture and as Mermaid text (which Markdown viewers draw)."""
    if not lineage or not lineage.get("nodes"):
        return []
    path = report_plots.stage_graph(lineage["nodes"], lineage["edges"], out / FIGURES / "stages.png")
    return [("h2", "Stage graph"), ("img", str(path), "The stages behind these results, inputs on the left"),
            ("mermaid", lineage["mermaid"])]


def stages_section(manifests: dict, events: list, run_id: str) -> list:
    """Every stage instance upstream of the report (and every other one the run's event log names)."""
    state = {}
    for e in events:
        if e.get("node") and e["event"] in ("cached", "finished", "failed", "skipped", "started"):
            state[e["node"]] = e
    nodes = dict(manifests)
    for node, e in state.items():  # branches of this run that do not feed the report
        if node not in nodes and e.get("key"):
            nodes[node] = {"node": node, "key": e["key"], "kind": "", "run": "", "timings": _timings(e)}
    rows = []
    for node, m in nodes.items():
        e = state.get(node)
        if e is not None and e["event"] == "cached":
            status = f"cached (from run {e.get('from_run', '?')})"
        elif e is not None and e["event"] in ("failed", "skipped"):
            status = e["event"]
        elif m.get("run") == run_id:
            status = "computed in this run"
        elif m.get("run"):
            status = f"cached (from run {m['run']})"
        else:
            status = "?"
        t = m.get("timings", {})
        started = time.strftime("%H:%M:%S", time.localtime(t["started"])) if t.get("started") else ""
        rows.append([f"`{node}`", m.get("kind", ""), f"`{m.get('key', '')}`", status,
                     _num(t.get("seconds"), 1), started])
    computed = [m["timings"]["seconds"] for m in manifests.values() if m.get("run") == run_id and m.get("timings")]
    start = next((e["t"] for e in events if e["event"] == "run_started"), None)
    blocks = [("h2", "Stages"),
              ("table", ["node", "kind", "key", "status", "seconds", "started"], rows),
              ("p", f"{len(rows)} stage instances; {len(computed)} computed in this run "
                    f"({sum(computed):.0f} s of stage time)"
                    + (f", {time.time() - start:.0f} s of wall time from the run's start to this report."
                       if start else "; the run's event log is not readable yet (a remote root uploads it at the "
                                     "end), so the statuses come from the manifests."))]
    return blocks


def _timings(event: dict) -> dict:
    """What the event log knows of a stage the report does not read the manifest of."""
    if event["event"] == "finished":
        return {k: event.get(k) for k in ("started", "finished", "seconds")}
    if event["event"] == "cached":
        return {"seconds": event.get("seconds")}
    return {}


def pretrain_section(pretrains: list, store, out: Path, previews: int) -> list:
    blocks = [("h2", "Pre-training")]
    if not pretrains:
        return blocks + [("p", "Absent: the report's inputs have no pre-training stage upstream.")]
    runs, shots = {}, []
    for m in pretrains:
        folder = store.local_dir(m)
        label = m["node"]
        metrics = folder / "metrics.jsonl"
        runs[label] = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()] \
            if metrics.is_file() else []
        pngs = sorted((folder / "previews").glob("*.png"))
        if previews > 0 and pngs:  # the first, the last, and evenly spaced ones between
            picks = sorted({round(i * (len(pngs) - 1) / max(1, previews - 1)) for i in range(previews)})
            for i in picks:
                dest = out / FIGURES / f"preview_{_slug(label)}_{pngs[i].name}"
                shutil.copyfile(pngs[i], dest)
                shots.append((dest, f"{label}, {pngs[i].stem.replace('_', ' ')}"))
    summary = []
    for m in pretrains:
        mm, p = m["metrics"], m["params"]
        summary.append([f"`{m['node']}`", p.get("loss", {}).get("objective", ""), p.get("model", {}).get(
            "num_gaussians", ""), "x".join(str(v) for v in p.get("input_size", [])), mm.get("steps", ""),
            _num(mm.get("loss"), 4), _num(mm.get("psnr"), 2), _num(mm.get("depth_abs_rel"), 3),
            _num(mm.get("samples_per_s"), 2)])
    blocks.append(("table", ["node", "objective", "Gaussians", "input", "steps", "final loss", "PSNR (dB)",
                             "depth AbsRel", "samples/s"], summary))
    for m in pretrains:
        if m["metrics"].get("evaluation"):
            blocks += learnt_vs_floor(m["node"], m["metrics"]["evaluation"])
    if any(runs.values()):
        fig = report_plots.pretrain_curves(runs, out / FIGURES / "pretrain_curves.png")
        blocks.append(("img", fig, "Pre-training: loss terms, PSNR of the rendered RGB, AbsRel of the rendered "
                                   "depth on LiDAR pixels, per step."))
    else:
        blocks.append(("p", "No metrics.jsonl in the pre-training output: no curves."))
    blocks.append(("h3", "Render previews"))
    if shots:
        blocks.append(("p", "Each preview: cameras of one sample, input RGB above the rendered RGB, LiDAR depth "
                            "above the rendered depth."))
        blocks += [("img", path, caption) for path, caption in shots]
    else:
        blocks.append(("p", "Absent: the pre-training output has no previews/."))
    return blocks


def learnt_vs_floor(node: str, ev: dict) -> list:
    """The pre-training evaluation (sqs/infer/evaluate_pretrain.py) as two tables: the network beside the floors a
    network blind to its images reaches, and where its Gaussians are, with the gates."""
    split = ev["split"]
    rows = []
    for name, label in (("network", "pre-trained network"), ("per_pixel_median", "per-pixel median of train"),
                        ("mean_render", "the network's own mean render"), ("constant_depth", "best constant depth"),
                        ("constant_colour", "best constant colour")):  # fmt: skip
        held, train = ev[split][name], ev["train"][name]
        rows.append([label, _num(held.get("l1"), 2), _num(held.get("abs_rel"), 3), _num(held.get("psnr"), 1),
                     _num(train.get("l1"), 2), _num(train.get("psnr"), 1)])  # fmt: skip
    blocks = [("h3", f"Learnt vs floor: `{node}`"),
              ("p", f"Depth at the render size on {ev[split]['samples']} {split} samples and "
                    f"{ev['train']['samples']} train samples (the floors are fitted on the latter)."),
              ("table", ["", f"{split} depth L1 (m)", f"{split} AbsRel", f"{split} PSNR (dB)", "train depth L1 (m)",
                         "train PSNR (dB)"], rows)]  # fmt: skip
    geo = ev["geometry"]
    share, auc = geo["surface_share"], geo["probe_auc"]
    train_share = geo.get("train_surface_share", {})  # absent from evaluations written before it existed
    net = ev[split]["network"]
    facts = [["position spread across samples (m, median)", _num(geo["position_spread_m"], 2)],
             ["render alpha where the LiDAR has a return / depth shown there ÷ LiDAR depth (medians)",
              f"{_num(net.get('alpha_median'), 2)} / {_num(net.get('shown_depth_ratio'), 2)}"],
             ["surface share: own scene / other scene", f"{_num(share['own'], 3)} / {_num(share['other_scene'], 3)}"],
             ["surface share on the train subset: own scene / other scene",
              f"{_num(train_share.get('own'), 3)} / {_num(train_share.get('other_scene'), 3)}"],
             ["surface share: untrained network / random points",
              f"{_num(share['untrained'], 3)} / {_num(share['random'], 3)}"],
             ["probe AUC: positions / + pre-trained features / + untrained",
              f"{_num(auc['position'], 3)} / {_num(auc['pretrained'], 3)} / {_num(auc['untrained'], 3)}"]]
    for name, gate in ev["gates"].items():
        verdict = "pass" if gate["passed"] else "fail"
        sign = "<=" if name == "depth" else ">="
        facts.append([f"gate {name} ({sign} {gate['threshold']})", f"{_num(gate['value'], 3)}: {verdict}"])
    return blocks + [("table", ["where the Gaussians are", ""], facts)]


def results_section(occupancy: list[Row], detection: list[Row]) -> list:
    """One row per setting and seed: occupancy IoU / mIoU and detection NDS / mAP, with the delta over the scratch
    branch of the same label fraction and seed. Several seeds add the means with their intervals and the paired
    differences (seed_blocks)."""
    blocks = [("h2", "Results")]
    if not occupancy and not detection:
        return blocks + [("p", "Absent: the report's inputs have no evaluate_occupancy or evaluate_detection "
                               "stages.")]
    keyed, seed_labels = {}, {}
    for task, rows in (("occ", occupancy), ("det", detection)):
        for r in rows:
            keyed.setdefault((r.setting, r.seed), {})[task] = r.metrics
            seed_labels.setdefault((r.setting, r.seed), r.label)
    labels = {setting: _setting_label([label for (s, _), label in seed_labels.items() if s == setting])
              for setting, _ in seed_labels}
    cols = _columns(bool(occupancy), bool(detection), _absent_classes(occupancy))
    rows = [[seed_labels[setting, seed]] + _result_row(setting, f"{seed}", values,
                                            keyed.get((("scratch", "-", setting[2]), seed), {}), cols)
            for (setting, seed), values in keyed.items()]
    blocks.append(("table", ["branch", "mode", "pre-training", "labels", "seed"] + _headers(cols), rows))
    if len({seed for _, seed in keyed}) > 1:
        blocks += seed_blocks(keyed, labels, cols)
    notes = []
    if not occupancy:
        notes.append("no occupancy branches (no evaluate_occupancy stage upstream)")
    if not detection:
        notes.append("no detection branches (no evaluate_detection stage upstream)")
    if not any(r.mode == "scratch" for r in occupancy + detection):
        notes.append("no scratch branch, so no deltas")
    text = "IoU / mIoU: SurroundOcc definitions, in %; mIoU-present: the mean over the classes the evaluated " \
           "samples contain. NDS / mAP: nuScenes definitions, in %. Δ: this row minus " \
           "the scratch row of the same label fraction and seed."
    if _absent_classes(occupancy):
        text += " Some classes have no labelled voxel here (" + ", ".join(_absent_classes(occupancy)) + \
                "), so mIoU-present is the headline; mIoU beside it scores each absent class 100 %, as " \
                "GaussianFormer's MeanIoU does (docs/reference-model.md, section 2.9)."
    if notes:
        text += " Absent: " + "; ".join(notes) + "."
    blocks.append(("p", text))
    return blocks


def floors_section(occupancy: list[Row], detection: list[Row]) -> list:
    """Each evaluated branch beside what predictors that never look at the cameras score on the same samples
    (the evaluations' `floors`: sqs/eval/occupancy_floors.py, sqs/eval/detection_floors.py), fitted on the
    labelled samples of that branch's fine-tuning."""
    blocks = []
    occ = [r for r in occupancy if r.metrics.get("floors")]
    if occ:
        rows = []
        for r in occ:
            prior, ground = r.metrics["floors"]["frequency_prior"], r.metrics["floors"]["ground_only"]
            rows.append([r.label, str(r.seed), _pair(r.metrics, "iou", "miou_present"),
                         _pair(prior, "iou", "miou_present"), _pair(ground, "iou", "miou_present")])
        blocks += [("h3", "Occupancy against its floors"),
                   ("table", ["branch", "seed", "model IoU / mIoU-present (%)", "frequency prior",
                              "ground only"], rows)]  # fmt: skip
    det = [r for r in detection if r.metrics.get("floors")]
    if det:
        rows = []
        for r in det:
            nothing, mean = r.metrics["floors"]["nothing"], r.metrics["floors"]["class_mean"]
            rows.append([r.label, str(r.seed), _pair(r.metrics, "NDS", "mAP", 100), _pair(nothing, "NDS", "mAP", 100),
                         _pair(mean, "NDS", "mAP", 100)])  # fmt: skip
        blocks += [("h3", "Detection against its floors"),
                   ("table", ["branch", "seed", "model NDS / mAP (%)", "predicting nothing", "class-mean boxes"],
                    rows)]  # fmt: skip
    if blocks:
        blocks = [("h2", "Floors")] + blocks + [("p", "A model that does not clear its floors has learnt where "
                                                      "things usually are, not what the cameras show.")]
    return blocks


def _pair(metrics: dict, a: str, b: str, scale: float = 1.0) -> str:
    value = lambda k: None if metrics.get(k) is None else scale * metrics[k]  # noqa: E731
    return f"{_num(value(a), 2)} / {_num(value(b), 2)}"


def finetune_section(tasks: dict, store, out: Path) -> list:
    """The fine-tunings' training-loss curves (one panel per task and label share, one line per branch) and
    whether they had flattened: per setting, the mean over its seeds of the loss over the last fifth of the
    steps and over the fifth before, and their relative change."""
    blocks = [("h2", "Fine-tuning curves")]
    panels, rows = {}, []
    for task, task_rows in tasks.items():
        settings, names = {}, {}
        for r in task_rows:
            names.setdefault(r.setting, []).append(r.label or r.mode)
        for r in task_rows:
            records = _finetune_records(r, store)
            if records:
                line = f"{_setting_label(names[r.setting])} s{r.seed}"  # a branch's seeds share a colour
                panels.setdefault(f"{task}, {100 * r.fraction:g} % labels", {})[line] = \
                    [(rec["step"], rec["loss"]) for rec in records]
                settings.setdefault(r.setting, []).append(records)
        for setting, runs in settings.items():
            late, before = zip(*(_last_fifths(records) for records in runs))
            if None in late or None in before:
                continue
            change = (statistics.mean(late) - statistics.mean(before)) / abs(statistics.mean(before))
            rows.append([task, setting[0], setting[1], f"{100 * setting[2]:g} %", str(len(runs)),
                         _num(statistics.mean(before), 4), _num(statistics.mean(late), 4), f"{100 * change:+.1f} %"])
    if not panels:
        return blocks + [("p", "Absent: no fine-tuning metrics.jsonl upstream.")]
    fig = report_plots.finetune_curves(panels, out / FIGURES / "finetune_curves.png")
    blocks.append(("img", fig, "Training loss per step (a running mean over 10 steps) of every fine-tuning branch."))
    blocks.append(("table", ["task", "mode", "pre-training", "labels", "seeds", "loss, 4th fifth",
                             "loss, last fifth", "change"], rows))
    blocks.append(("p", "Loss means over the seeds of each setting; a change near 0 says the curve had flattened "
                        "by the end of training."))
    return blocks


def _finetune_records(row: Row, store) -> list[dict]:
    """The fine-tuning's metrics.jsonl records that have a loss, or [] (no fine-tuning manifest or file)."""
    if row.finetune is None:
        return []
    path = store.local_dir(row.finetune) / "metrics.jsonl"
    if not path.is_file():
        return []
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in records if isinstance(r.get("loss"), (int, float)) and "step" in r]


def _last_fifths(records: list[dict]) -> tuple[float | None, float | None]:
    """Mean loss over the last fifth of the steps and over the fifth before it (None where a fifth is empty)."""
    last = max(r["step"] for r in records)
    fifth = last / 5

    def mean(lo, hi):
        values = [r["loss"] for r in records if lo < r["step"] <= hi]
        return statistics.mean(values) if values else None

    return mean(last - fifth, last), mean(last - 2 * fifth, last - fifth)


def _setting_label(labels: list[str]) -> str:
    """One name for a setting's branches: their shared label, or what their labels share before a seed suffix
    ("sqs-100-s0", "sqs-100-s1" -> "sqs-100")."""
    if len(set(labels)) == 1:
        return labels[0]
    prefix = os.path.commonprefix(labels).rstrip("0123456789")
    prefix = prefix[:-2] if prefix.endswith(("-s", "_s")) else prefix
    return prefix.rstrip("-_") or labels[0]


def seed_blocks(keyed: dict, labels: dict, cols: list) -> list:
    """Across seeds: each setting's mean with its 95 % interval, then the paired differences a study is about
    (each pre-trained setting minus scratch at the same labels, and settings of one mode whose pre-training differs,
    such as Table 3's rows D and E), taken seed by seed."""
    per_seed = {}  # setting -> column -> {seed: value}
    for (setting, seed), values in keyed.items():
        for task, name, _, scale in cols:
            value = _metric(values.get(task, {}), name)
            if value is not None:
                per_seed.setdefault(setting, {}).setdefault((task, name), {})[seed] = scale * value
    names = [name for _, _, name, _ in cols]
    rows = []
    for setting, columns in per_seed.items():
        seeds = {s for v in columns.values() for s in v}
        cells = [t_interval(list(columns[(t, n)].values())).format() if (t, n) in columns else ""
                 for t, n, _, _ in cols]
        rows.append([labels[setting], setting[0], setting[1], f"{100 * setting[2]:g} %", str(len(seeds))] + cells)
    blocks = [("p", "Across seeds: mean ± the half-width of its 95 % interval (Student's t over seeds)."),
              ("table", ["branch", "mode", "pre-training", "labels", "seeds"] + names, rows)]
    pairs = _comparisons(list(per_seed))
    if pairs:
        rows = []
        for a, b in pairs:
            diffs = [paired_difference(per_seed[a].get((t, n), {}), per_seed[b].get((t, n), {}))
                     for t, n, _, _ in cols]
            shared = max((d.n for d in diffs if d is not None), default=0)
            beyond = [name for name, d in zip(names, diffs) if d is not None and d.excludes_zero]
            rows.append([f"{labels[a]} − {labels[b]}", f"{100 * a[2]:g} %", str(shared)]
                        + ["" if d is None else d.format(sign=True) for d in diffs] + [", ".join(beyond) or "none"])
        blocks += [("p", "Paired differences over the seeds both settings ran (mean ± 95 % interval). An interval "
                         "that contains 0 is no effect: the difference is within the spread across seeds."),
                   ("table", ["comparison", "labels", "seeds"] + [f"Δ{n}" for n in names]
                    + ["beyond the seed spread"], rows)]
    return blocks


def _comparisons(settings: list) -> list:
    """(a, b) pairs at one label fraction: every setting against scratch, and one mode's differing pre-trainings."""
    pairs = []
    for a in settings:
        scratch = ("scratch", "-", a[2])
        if a[0] != "scratch" and scratch in settings:
            pairs.append((a, scratch))
    for i, a in enumerate(settings):
        for b in settings[i + 1:]:
            if a[0] == b[0] != "scratch" and a[2] == b[2] and a[1] != b[1]:
                pairs.append((a, b))
    return pairs


def _absent_classes(occupancy: list[Row]) -> list[str]:
    """The classes some evaluated branch has no labelled voxel of (its metrics' "absent"), in first-seen order."""
    names = [c for r in occupancy for c in r.metrics.get("absent") or ()]
    return list(dict.fromkeys(names))


def _columns(occ: bool, det: bool, absent: list[str] = ()) -> list:
    """The results' metric columns. Where a class is absent (synthetic data, a small subset) the convention's mIoU
    scores it 100 %, which lifts mIoU above what was learnt: mIoU over the present classes leads, mIoU beside it.
    On nuScenes val every class is present, the two are equal and mIoU leads."""
    cols = []
    if occ:
        miou, present = ("occ", "miou", "mIoU", 1.0), ("occ", "miou_present", "mIoU-present", 1.0)
        cols += [("occ", "iou", "IoU", 1.0)] + ([present, miou] if absent else [miou, present])
    if det:  # the detection metrics are fractions (devkit convention): shown in % like the paper's tables
        cols += [("det", "NDS", "NDS", 100.0), ("det", "mAP", "mAP", 100.0)]
    return cols


def _headers(cols: list) -> list:
    return [h for _, _, name, _ in cols for h in (name, f"Δ{name}")]


def _metric(metrics: dict, name: str):
    value = metrics.get(name, metrics.get(name.lower()))
    return value if isinstance(value, (int, float)) and not math.isnan(value) else None


def _result_row(setting: tuple, seed: str, values: dict, scratch: dict, cols: list) -> list:
    mode, objective, fraction = setting
    row = [mode, objective, f"{100 * fraction:g} %", seed]
    for task, name, _, scale in cols:
        value = _metric(values.get(task, {}), name)
        base = _metric(scratch.get(task, {}), name)
        row.append(_num(None if value is None else scale * value, 2))
        delta = None if value is None or base is None or mode == "scratch" else scale * (value - base)
        row.append("" if delta is None else f"{delta:+.2f}")
    return row


def _mean_metrics(metrics: list) -> dict:
    names = {k for m in metrics for k, v in m.items() if isinstance(v, (int, float))}
    out = {}
    for name in names:
        values = [m[name] for m in metrics if isinstance(m.get(name), (int, float)) and not math.isnan(m[name])]
        if values:
            out[name] = sum(values) / len(values)
    return out


def per_class_section(occupancy: list[Row]) -> list:
    blocks = [("h2", "Per-class occupancy IoU")]
    rows_with = [r for r in occupancy if isinstance(r.metrics.get("per_class"), dict)]
    if not rows_with:
        return blocks + [("p", "Absent: no evaluate_occupancy stage upstream of the report.")]
    classes = list(rows_with[0].metrics["per_class"])
    header = ["class"] + [f"`{r.node}`" for r in rows_with]
    rows = [[c] + [_class_cell(r.metrics, c) for r in rows_with] for c in classes]
    means = [("**mIoU**", "miou"), ("**mIoU-present**", "miou_present")]
    for name, key in means[::-1] if _absent_classes(rows_with) else means[:1]:
        rows.append([name] + [_num(r.metrics.get(key), 2) for r in rows_with])
    rows.append(["**IoU** (geometry)"] + [_num(r.metrics.get("iou"), 2) for r in rows_with])
    samples = sorted({str(r.metrics.get("samples", "?")) for r in rows_with})
    splits = sorted({str(r.metrics.get("split") or "all") for r in rows_with})
    return blocks + [("table", header, rows),
                     ("p", f"IoU in % per class, over {', '.join(samples)} samples of split {', '.join(splits)}; "
                           + (f"{ABSENT}: no evaluated voxel is labelled with the class (mIoU counts it as 100 %, "
                              "mIoU-present leaves it out); " if _absent_classes(rows_with) else "")
                           + "each evaluate stage's per_class.csv has the counts.")]


def _class_cell(metrics: dict, name: str) -> str:
    """A class's IoU in %, or ABSENT where the evaluated voxels hold none of it."""
    return ABSENT if name in (metrics.get("absent") or ()) else _num(metrics["per_class"].get(name), 2)


def data_efficiency_section(occupancy: list[Row], out: Path) -> list:
    blocks = [("h2", "Data efficiency")]
    fractions = sorted({r.fraction for r in occupancy})
    if len(fractions) < 2:
        ran = f"only {100 * fractions[0]:g} % of the labels" if fractions else "no occupancy fine-tuning"
        return blocks + [("p", f"Absent: this pipeline ran {ran}; the study needs branches at several "
                               "label_fraction values (pipelines/ablation.toml runs 10/25/50/100 %).")]
    curves = {}
    for setting in dict.fromkeys((r.mode, r.objective) for r in occupancy):
        points = {}
        for r in occupancy:
            if (r.mode, r.objective) == setting and _metric(r.metrics, "miou") is not None:
                points.setdefault(r.fraction, []).append(r.metrics)
        if len(points) >= 2:
            label = setting[0] if setting[1] == "-" else f"{setting[0]} ({setting[1]})"
            means = {f: _mean_metrics(ms) for f, ms in sorted(points.items())}
            curves[label] = {"fraction": list(means), "iou": [m["iou"] for m in means.values()],
                             "miou": [m["miou"] for m in means.values()]}
    if not curves:
        return blocks + [("p", "Absent: no setting has scores at two label fractions.")]
    fig = report_plots.data_efficiency(curves, out / FIGURES / "data_efficiency.png")
    return blocks + [("img", fig, "IoU and mIoU against the share of labelled fine-tuning samples (means over "
                                  "seeds where several ran).")]


def _num(value, digits: int) -> str:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(value):
        return "" if value is None else str(value)
    return f"{value:.{digits}f}"


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text).strip("_")
