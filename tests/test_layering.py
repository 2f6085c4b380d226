"""Imports point down (DESIGN.md, docs/architecture.md): every `sqs` module's imports, read with `ast` from the
files (at module level and inside functions, where the stages defer their heavy imports), held against the floors
declared in FLOORS. A part may import its own floor's siblings and every floor below, never one above; siblings
never import one another in a circle; the ground imports only the standard library.

    python tests/test_layering.py          # the floors, the arrows between parts (with counts), what breaks them
"""

from __future__ import annotations

import ast
import shutil
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import sqs

PACKAGE_DIR = Path(sqs.__file__).resolve().parent

# The floors, top first. A part is a subpackage or module of sqs ("" is sqs/__init__.py itself).
FLOORS = (
    ("cli",),  # the `sqs` command line
    ("pipeline",),  # the stage graph, the cache, the executor, the stages that call the floor below
    ("infer", "train", "eval"),  # beside one another: export and evaluation, training loops, metrics and report
    ("model",),  # the networks, the renderer, the heads
    ("data",),  # readers, shards, synthetic scenes, loaders
    ("config", "progress", ""),  # the ground: range types, dataclass loading, presets; progress (no torch, no Ray)
)
HEIGHT = {part: len(FLOORS) - i for i, parts in enumerate(FLOORS) for part in parts}
GROUND = FLOORS[-1]


@dataclass(frozen=True)
class Arrow:
    """One import of an sqs module: `source` (in file `path`, at `line`) imports `target`."""

    path: str
    line: int
    source: str
    target: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.source} -> {self.target}"


def part_of(module: str) -> str:
    """The part a dotted sqs module stands in: its name one below sqs ("" for sqs itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def floor_name(part: str) -> str:
    return f"sqs.{part}" if part else "sqs"


def module_imports(source: str, module: str, path: str, package_dir: Path = PACKAGE_DIR) -> tuple[list, list]:
    """(the sqs modules `source` imports as Arrows, the other top-level modules it imports as (line, name)) for the
    text of `module` (dotted, "sqs.model.detector"; a package's __init__ is the package's name, with `path` ending
    in __init__.py). Relative imports are resolved; `from P import M` names the module P.M where package_dir holds
    one (`from sqs import cli` is sqs.cli), else P; `importlib.import_module("sqs...")` with a literal name counts
    too."""
    tree = ast.parse(source, path)
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    ours, others = [], []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            targets = [_submodule(package_dir, base, alias.name) for alias in node.names]
        elif _is_import_module(node):
            targets = [node.args[0].value]
        else:
            continue
        for target in dict.fromkeys(targets):  # `from P import a, b`: one arrow to P
            if target == "sqs" or target.startswith("sqs."):
                ours.append(Arrow(path, node.lineno, module, target))
            else:
                others.append((node.lineno, target.split(".")[0]))
    return sorted(ours, key=lambda a: a.line), sorted(others)


def _submodule(package_dir: Path, base: str, name: str) -> str:
    """`base.name` where package_dir holds that module (`from sqs.eval import report`), else `base` (a name
    defined in base: `from sqs.eval.report import write_report`)."""
    if base != "sqs" and not base.startswith("sqs."):
        return base
    folder = package_dir.joinpath(*base.split(".")[1:], name)
    return f"{base}.{name}" if folder.with_suffix(".py").is_file() or (folder / "__init__.py").is_file() else base


def _is_import_module(node) -> bool:
    if not (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)):  # fmt: skip
        return False
    f = node.func
    return (isinstance(f, ast.Attribute) and f.attr == "import_module") or (isinstance(f, ast.Name)
                                                                            and f.id in ("import_module", "__import__"))


def package_imports(package_dir: Path = PACKAGE_DIR) -> tuple[list, dict]:
    """(every Arrow of the package's modules, {path: [(line, top-level module)]} of the ground's other imports)."""
    arrows, ground_others = [], {}
    root = package_dir.parent
    for path in sorted(package_dir.rglob("*.py")):
        rel = path.relative_to(root)
        module = ".".join(rel.with_suffix("").parts)
        module = module.removesuffix(".__init__")
        ours, others = module_imports(path.read_text(), module, str(rel), package_dir)
        arrows += ours
        if part_of(module) in GROUND and (module == "sqs" or module == f"sqs.{part_of(module)}"):
            ground_others[str(rel)] = others
    return arrows, ground_others


def wrong_way(arrows: list) -> list[str]:
    """One message per arrow that runs up a floor, or that starts or ends in a part on no floor."""
    problems = []
    for a in arrows:
        src, dst = part_of(a.source), part_of(a.target)
        for part in dict.fromkeys((src, dst)):
            if part not in HEIGHT:
                problems.append(f"{a}: {floor_name(part)} is on no floor (declare it in FLOORS, "
                                f"tests/test_layering.py)")  # fmt: skip
        if src in HEIGHT and dst in HEIGHT and HEIGHT[dst] > HEIGHT[src]:
            problems.append(f"{a}: runs up, {floor_name(src)} (floor {HEIGHT[src]}) imports {floor_name(dst)} "
                            f"(floor {HEIGHT[dst]})")  # fmt: skip
    return problems


def circles(arrows: list) -> list[str]:
    """One message per arrow between two siblings of one floor that closes a circle of siblings."""
    first: dict[tuple[str, str], Arrow] = {}
    for a in arrows:
        src, dst = part_of(a.source), part_of(a.target)
        if src != dst and src in HEIGHT and HEIGHT[src] == HEIGHT.get(dst):
            first.setdefault((src, dst), a)

    def route(start: str, goal: str, seen=()) -> list | None:
        for (s, d) in first:
            if s == start and d not in seen:
                if d == goal:
                    return [d]
                rest = route(d, goal, seen + (d,))
                if rest is not None:
                    return [d] + rest
        return None

    problems = []
    for (src, dst), a in first.items():
        back = route(dst, src)
        if back is not None:
            loop = " -> ".join(floor_name(p) for p in [src, dst] + back)
            problems.append(f"{a}: siblings in a circle, {loop}")
    return problems


def not_standard(ground_others: dict) -> list[str]:
    """One message per import of the ground that is not the standard library's (torch, Ray, numpy, ...)."""
    return [f"{path}:{line}: the ground imports {name} (it may import only the standard library)"
            for path, others in ground_others.items() for line, name in others
            if name not in sys.stdlib_module_names and name != "__future__"]  # fmt: skip


def test_every_import_points_down():
    arrows, _ = package_imports()
    assert len(arrows) > 100  # the package was read (each part imports others)
    problems = wrong_way(arrows)
    assert not problems, "imports that run up a floor:\n" + "\n".join(problems)


def test_no_siblings_import_one_another_in_a_circle():
    problems = circles(package_imports()[0])
    assert not problems, "\n".join(problems)


def test_the_ground_imports_only_the_standard_library():
    arrows, ground_others = package_imports()
    assert "sqs/config.py" in ground_others
    problems = not_standard(ground_others)
    assert not problems, "\n".join(problems)


def test_an_upward_import_inside_a_function_is_named_by_file_line_and_arrow():
    source = (
        "import numpy as np\n"
        "from sqs.data.dataset import ShardDataset\n"
        "from . import interaction\n"
        "\n"
        "def build(path):\n"
        "    from sqs.pipeline.graph import load  # the model reaching up for the orchestrator\n"
        "    return load(path)\n"
    )
    arrows, others = module_imports(source, "sqs.model.example", "sqs/model/example.py")
    assert [str(a) for a in arrows] == ["sqs/model/example.py:2: sqs.model.example -> sqs.data.dataset",
                                        "sqs/model/example.py:3: sqs.model.example -> sqs.model.interaction",
                                        "sqs/model/example.py:6: sqs.model.example -> sqs.pipeline.graph"]
    assert others == [(1, "numpy")]
    assert wrong_way(arrows) == ["sqs/model/example.py:6: sqs.model.example -> sqs.pipeline.graph: runs up, "
                                 "sqs.model (floor 3) imports sqs.pipeline (floor 5)"]


def test_relative_and_package_level_upward_imports_are_resolved():
    source = "from ..train import loop\nfrom sqs import cli\nfrom sqs import __version__\n"
    arrows, _ = module_imports(source, "sqs.data.example", "sqs/data/example.py")
    assert [a.target for a in arrows] == ["sqs.train.loop", "sqs.cli", "sqs"]
    assert [p.split(": ", 2)[2] for p in wrong_way(arrows)] == [
        "runs up, sqs.data (floor 2) imports sqs.train (floor 4)",
        "runs up, sqs.data (floor 2) imports sqs.cli (floor 6)"]  # fmt: skip


def test_an_import_of_a_part_on_no_floor_is_refused():
    arrows, _ = module_imports("import sqs.plugins.extra\n", "sqs.model.example", "sqs/model/example.py")
    assert wrong_way(arrows) == ["sqs/model/example.py:1: sqs.model.example -> sqs.plugins.extra: sqs.plugins is "
                                 "on no floor (declare it in FLOORS, tests/test_layering.py)"]


def test_siblings_importing_each_other_are_a_circle():
    arrows = [Arrow("sqs/train/a.py", 3, "sqs.train.a", "sqs.infer.b"),
              Arrow("sqs/infer/b.py", 7, "sqs.infer.b", "sqs.train.c"),
              Arrow("sqs/infer/b.py", 8, "sqs.infer.b", "sqs.eval.d")]  # fmt: skip
    assert wrong_way(arrows) == []
    assert circles(arrows) == ["sqs/train/a.py:3: sqs.train.a -> sqs.infer.b: siblings in a circle, sqs.train -> "
                               "sqs.infer -> sqs.train",
                               "sqs/infer/b.py:7: sqs.infer.b -> sqs.train.c: siblings in a circle, sqs.infer -> "
                               "sqs.train -> sqs.infer"]  # fmt: skip
    assert circles(arrows[1:]) == []


def test_a_third_party_import_on_the_ground_is_named():
    ours, others = module_imports("import math\nimport torch\nfrom ray import train\n", "sqs.config", "sqs/config.py")
    assert not_standard({"sqs/config.py": others}) == [
        "sqs/config.py:2: the ground imports torch (it may import only the standard library)",
        "sqs/config.py:3: the ground imports ray (it may import only the standard library)"]  # fmt: skip


def test_an_upward_import_added_to_a_copy_of_the_package_fails(tmp_path):
    copy = tmp_path / "sqs"
    shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert wrong_way(package_imports(copy)[0]) == []
    geometry = copy / "data" / "geometry.py"
    lines = geometry.read_text().splitlines()
    geometry.write_text("\n".join(lines + ["", "", "def _report():", "    from sqs.eval import report",
                                           "    return report", ""]))  # fmt: skip
    line = len(lines) + 4
    assert wrong_way(package_imports(copy)[0]) == [
        f"sqs/data/geometry.py:{line}: sqs.data.geometry -> sqs.eval.report: runs up, sqs.data (floor 2) imports "
        f"sqs.eval (floor 4)"]  # fmt: skip


def describe(package_dir: Path = PACKAGE_DIR) -> str:
    """The floors, top first, each part's arrows to other parts with their counts, and every problem found."""
    arrows, ground_others = package_imports(package_dir)
    between = Counter((part_of(a.source), part_of(a.target)) for a in arrows
                      if part_of(a.source) != part_of(a.target))  # fmt: skip
    out = []
    for i, parts in enumerate(FLOORS):
        out.append(f"floor {len(FLOORS) - i}: " + ", ".join(floor_name(p) for p in parts))
        for part in parts:
            for (src, dst), n in sorted(between.items(), key=lambda kv: (-HEIGHT.get(kv[0][1], 0), kv[0][1])):
                if src == part:
                    out.append(f"    {floor_name(src)} -> {floor_name(dst)}  {n}")
    problems = wrong_way(arrows) + circles(arrows) + not_standard(ground_others)
    out.append(f"{len(arrows)} imports of sqs modules; {len(problems)} against the floors")
    return "\n".join(out + problems)


if __name__ == "__main__":
    print(describe())
