"""The configuration types every floor uses: TOML tables into plain dataclasses, checked field by field before
anything runs, and presets as complete values. The ground floor of the package: it imports nothing of `sqs`,
no torch and no Ray, so loading a pipeline file (sqs/pipeline/graph.py) stays cheap (docs/architecture.md).

TOML has no null and no tuple: a field typed `X | None` is left out to mean None, and a field typed
`tuple[...]` accepts a TOML array. A field typed as a dataclass takes a table, checked field by field in turn
and applied on top of the field's current value (so `model = { num_gaussians = 1000 }` changes one field of the
preset's model and keeps the rest); a class with named complete values in its `presets` starts from the one
its `preset` key names (`preset_base`; the training recipes, sqs/train/recipe.py). Numbers, booleans, strings,
arrays and tables are checked against the annotation; a field may also carry a range with `typing.Annotated`:

    shard_size: Annotated[int, POSITIVE] = 32
    depth_range: Annotated[tuple[float, float], INCREASING] = (1.0, 50.0)
    label_fraction: Annotated[float, FRACTION] = 1.0
    pc_range: Annotated[tuple[float, ...], BOX] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    backbone_style: Annotated[str, OneOf(("pytorch", "caffe"))] = "pytorch"

Every error names the place (`pipelines/demo.toml: stages.pretrain.model.embed_dims`), the value and what was
expected, so a bad `--set` fails at load time with exit 2 instead of inside a Ray worker an hour later.

Presets. A configuration class with presets (its `presets`, a class attribute of complete values: every field
set, nested tables included) leaves a field None to mean "the preset's"; its `__post_init__` calls
`resolve_preset`, which fills those fields from the preset its `preset` field names and applies a nested table of
changes on top of the preset's value (`replace_fields`). `as_tuples` turns the lists that TOML and JSON give into
the tuples of the frozen fields.
"""

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass


class PipelineError(ValueError):
    """A pipeline file, an override or a reference in it is wrong; the message names the file and the field.

    A message is one line, cut to MESSAGE_CHARS: the value it quotes may be a 10 MB string."""

    def __init__(self, message: str):
        if len(message) > MESSAGE_CHARS:
            cut = len(message) - MESSAGE_CHARS
            message = f"{message[:MESSAGE_CHARS - 200]} ...({cut} characters cut)... {message[-200:]}"
        super().__init__(message)


MESSAGE_CHARS = 1000


@dataclass(frozen=True)
class Range:
    """Bounds on a number (or on every number of an array): `gt`/`ge` below, `lt`/`le` above."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def check(self, value, where: str) -> None:
        for item in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(item, (int, float)) and not self._holds(item):
                raise PipelineError(f"{where}: {value!r} is out of range (expected {self})")

    def _holds(self, x) -> bool:
        return (math.isfinite(x) and (self.gt is None or x > self.gt) and (self.ge is None or x >= self.ge)
                and (self.lt is None or x < self.lt) and (self.le is None or x <= self.le))

    def __str__(self) -> str:
        parts = [f"{op} {_bound(bound)}" for op, bound in ((">", self.gt), (">=", self.ge), ("<", self.lt),
                                                           ("<=", self.le)) if bound is not None]
        return "a finite number " + " and ".join(parts) if parts else "a finite number"


def _bound(bound: float) -> str:
    """A bound as a person reads it: 1000000, not 1e+06."""
    return str(int(bound)) if float(bound).is_integer() else f"{bound:g}"


@dataclass(frozen=True)
class Increasing:
    """An array whose numbers strictly increase, like a (near, far) range."""

    def check(self, value, where: str) -> None:
        if any(b <= a for a, b in zip(value, value[1:])):
            raise PipelineError(f"{where}: {value!r} must be strictly increasing")


@dataclass(frozen=True)
class Box:
    """An axis-aligned box as (x0, y0, z0, x1, y1, z1): each minimum below its maximum."""

    def check(self, value, where: str) -> None:
        half = len(value) // 2
        if len(value) != 6 or any(value[i] >= value[i + half] for i in range(half)):
            raise PipelineError(f"{where}: {value!r} must be (x0, y0, z0, x1, y1, z1) with each minimum below "
                                "its maximum")


@dataclass(frozen=True)
class OneOf:
    """A value from a fixed set: strings (a renderer backend) or integers (a ResNet depth)."""

    values: tuple

    def check(self, value, where: str) -> None:
        if value not in self.values:
            raise PipelineError(f"{where}: expected one of {', '.join(map(repr, self.values))}, got {value!r}")


@dataclass(frozen=True)
class Matches:
    """A string that matches `pattern` whole; `what` says in words what that is."""

    pattern: str
    what: str

    def check(self, value, where: str) -> None:
        if not re.fullmatch(self.pattern, value):
            raise PipelineError(f"{where}: expected {self.what}, got {value!r}")


CHECKS = (Range, Increasing, Box, OneOf, Matches)
POSITIVE = Range(gt=0)
NON_NEGATIVE = Range(ge=0)
FRACTION = Range(gt=0, le=1)  # a share of something: (0, 1]
PROBABILITY = Range(ge=0, le=1)
INCREASING = Increasing()
# a torch device a stage may be told to use; "" lets the stage choose (CUDA when available, else CPU)
DEVICE = Matches(r"|cpu|cuda(:[0-9]+)?", "'' (CUDA when available, else CPU), 'cpu', 'cuda' or 'cuda:N'")
BOX = Box()
# a side of an image in pixels: at most sqs/data/images.py's MAX_SIDE, the largest image decoded (16384^2 RGB is
# 768 MiB); an input, render or ingest size above it is no image any stage could make
IMAGE_SIDE = Range(gt=0, le=16384)


def preset_base(cls, table: dict):
    """The complete value a table of dataclass `cls` is applied on top of: the preset it names (its `preset`
    key, else the class's default `preset`) from `cls.presets`, a class attribute of complete values; None for a
    class without presets or a name it does not have (the class then refuses the name itself)."""
    presets = getattr(cls, "presets", None)
    if not presets:
        return None
    default = next((f.default for f in dataclasses.fields(cls) if f.name == "preset"), "")
    return presets.get(table.get("preset", default))


def from_table(cls, table: dict, where: str, base=None):
    """An instance of dataclass `cls`: `base` (default: the preset the table names, see `preset_base`, else the
    class's defaults) with `table`'s keys applied, after checking that every key is a field and every value has
    the field's type and range."""
    if not isinstance(table, dict):
        raise PipelineError(f"{where}: expected a table, got {table!r}")
    if base is None:
        base = preset_base(cls, table)
    hints = typing.get_type_hints(cls, include_extras=True)
    names = [f.name for f in dataclasses.fields(cls)]
    values = {}
    for name, value in table.items():
        if name not in hints or name not in names:
            raise PipelineError(f"{where}.{name}: unknown field (known: {', '.join(names) or 'none'})")
        current = getattr(base, name) if base is not None else None
        values[name] = coerce(value, hints[name], f"{where}.{name}", current)
    try:
        return cls(**values) if base is None else dataclasses.replace(base, **values)
    except (TypeError, ValueError) as e:  # a field without a default left out, or the class's own checks
        raise PipelineError(f"{where}: {e}") from None


def coerce(value, annotation, where: str, current=None):
    """`value` checked against `annotation` (arrays become tuples where the field is a tuple; a table becomes the
    field's dataclass, applied on top of `current` when there is one)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        value = coerce(value, args[0], where, current)
        for check in args[1:]:
            if isinstance(check, CHECKS):
                check.check(value, where)
        return value
    if annotation is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(value, annotation, args, where, current)
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        base = current if isinstance(current, annotation) else None
        return from_table(annotation, value, where, base)
    if annotation is bool:
        if not isinstance(value, bool):
            raise PipelineError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation in (int, float):
        return _number(value, annotation, where)
    if annotation is str:
        if not isinstance(value, str):
            raise PipelineError(f"{where}: expected a string, got {value!r}")
        return value
    if annotation in (tuple, list) or origin in (tuple, list):
        return _array(value, annotation, origin, args, where)
    if annotation is dict or origin is dict:
        if not isinstance(value, dict):
            raise PipelineError(f"{where}: expected a table, got {value!r}")
        return value
    return value


def _coerce_union(value, annotation, args, where: str, current):
    errors = []
    for option in args:
        if option is type(None):
            continue
        try:
            return coerce(value, option, where, current)
        except PipelineError as e:
            errors.append(str(e))
    raise PipelineError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {annotation}")


def _number(value, annotation, where: str):
    ok = isinstance(value, int) if annotation is int else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok:
        raise PipelineError(f"{where}: expected {'an integer' if annotation is int else 'a number'}, got {value!r}")
    if annotation is float and not math.isfinite(value):
        raise PipelineError(f"{where}: expected a finite number, got {value!r}")
    return float(value) if annotation is float else value


def _array(value, annotation, origin, args, where: str):
    if not isinstance(value, (list, tuple)):
        raise PipelineError(f"{where}: expected an array, got {value!r}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(args) != len(value):
            raise PipelineError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
        item_types = args
    else:
        item_types = (args[0] if args else typing.Any,) * len(value)
    items = [coerce(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, item_types))]
    return tuple(items) if tuple in (annotation, origin) else items


def as_tuples(value):
    """Lists (as TOML and JSON give them) -> tuples, recursively, for the frozen configs' tuple fields."""
    if isinstance(value, dict):
        return {k: as_tuples(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return tuple(as_tuples(v) for v in value)
    return value


def replace_fields(base, changes, where: str):
    """`dataclasses.replace(base, **changes)` for a dict of changes (an instance of base's class is taken
    whole), refusing a field `base` does not have with an error naming `where` (the config table) and the field."""
    if isinstance(changes, type(base)):
        return changes
    if not isinstance(changes, dict):
        raise ValueError(f"{where}: expected a table of {type(base).__name__} fields, got {changes!r}")
    names = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown {type(base).__name__} field "
                         f"(known: {', '.join(sorted(names))})")  # fmt: skip
    return dataclasses.replace(base, **as_tuples(changes))


def resolve_preset(cfg, where: str, nested: tuple[str, ...] = ()) -> None:
    """Fill the frozen dataclass `cfg` from its preset (`type(cfg).presets[cfg.preset]`): each field left None
    takes the preset's value, each field in `nested` (a dataclass-typed table) given as a dict of changes is the
    preset's value with them on top. A preset (built with every field set) resolves to itself. Errors name
    `where` and the field."""
    presets = type(cfg).presets
    if cfg.preset not in presets:
        if all(getattr(cfg, f.name) is not None for f in dataclasses.fields(cfg)):
            return  # building a preset itself: complete already
        raise ValueError(f"{where}.preset: expected one of {sorted(presets)}, got {cfg.preset!r}")
    base = presets[cfg.preset]
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in nested:
            value = getattr(base, f.name) if value is None else replace_fields(getattr(base, f.name), value,
                                                                               f"{where}.{f.name}")
        elif value is None:
            value = getattr(base, f.name)
        elif isinstance(value, list):
            value = as_tuples(value)
        object.__setattr__(cfg, f.name, value)

