"""TOML tables into plain dataclasses, with errors that name the table and the field.

TOML has no null and no tuple: a field typed `X | None` is left out to mean None, and a field typed
`tuple[...]` accepts a TOML array. Only the types the pipeline files use are checked (numbers, booleans,
strings, arrays of those, tables); anything else is passed through unchanged.
"""

import dataclasses
import types
import typing


class PipelineError(ValueError):
    """A pipeline file, an override or a reference in it is wrong; the message names the file and the field."""


def from_table(cls, table: dict, where: str):
    """`cls(**table)` after checking every key is a field of `cls` and every value has the field's type."""
    if not isinstance(table, dict):
        raise PipelineError(f"{where}: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    values = {}
    for name, value in table.items():
        if name not in hints or name not in names:
            raise PipelineError(f"{where}.{name}: unknown field (known: {', '.join(names) or 'none'})")
        values[name] = coerce(value, hints[name], f"{where}.{name}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:  # a field without a default left out, or the class's own checks
        raise PipelineError(f"{where}: {e}") from None


def coerce(value, annotation, where: str):
    """`value` checked against `annotation` (arrays become tuples where the field is a tuple)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in args:
            if option is type(None):
                continue
            try:
                return coerce(value, option, where)
            except PipelineError as e:
                errors.append(str(e))
        raise PipelineError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {annotation}")
    if annotation is bool:
        if not isinstance(value, bool):
            raise PipelineError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation in (int, float):
        ok = isinstance(value, int) if annotation is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok:
            raise PipelineError(f"{where}: expected {'an integer' if annotation is int else 'a number'}, got {value!r}")
        return float(value) if annotation is float else value
    if annotation is str:
        if not isinstance(value, str):
            raise PipelineError(f"{where}: expected a string, got {value!r}")
        return value
    if annotation in (tuple, list) or origin in (tuple, list):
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
    if annotation is dict or origin is dict:
        if not isinstance(value, dict):
            raise PipelineError(f"{where}: expected a table, got {value!r}")
        return value
    return value
