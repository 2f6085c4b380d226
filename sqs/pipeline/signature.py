"""A stage function's signature: its parameter class and its typed inputs, checked against a pipeline file.

    def NAME(ctx, p: Params, a: Dataset, b: Export | None = None, **rest: Evaluation) -> dict

After `ctx` and `p`, each parameter is one input, annotated with an `outputs.Output` class (or a union of
them, or `X | None` with a default for an optional input); a `**name` parameter gathers any number of inputs
(`"evaluate[*]"` branches, named by node id). An input of the pipeline file is bound to the parameter of its
name when there is one, else to the one parameter whose class reads its producer's kind, else to the `**`
parameter. Anything left over is an error naming the pipeline file and the stage: an input no parameter takes
(extra), a parameter without a default that gets none (missing), an input of a kind its parameter does not
read (wrongly kinded).
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import dataclass

from sqs.config import PipelineError
from sqs.pipeline.outputs import Output


@dataclass
class InputParam:
    name: str
    classes: tuple  # the Output classes the parameter accepts
    required: bool
    gathers: bool = False  # a **name parameter

    def reads(self, kind: str):
        """The class of this parameter that reads outputs of `kind`, or None."""
        return next((c for c in self.classes if c.reads(kind)), None)

    def describe(self) -> str:
        kinds = " | ".join(c.__name__ for c in self.classes)
        return f"**{self.name}: {kinds}" if self.gathers else f"{self.name}: {kinds}" + ("" if self.required else "?")


def stage_hints(fn) -> dict:
    """The evaluated annotations of a stage function."""
    try:
        return typing.get_type_hints(fn)
    except NameError as e:
        raise PipelineError(f"stage function {fn.__name__}: annotation {e.name!r} names nothing") from None


def params_type(fn):
    """The dataclass a stage function takes its parameters as (its second argument's annotation), or None for a
    function that takes the plain dict."""
    args = list(inspect.signature(fn).parameters.values())
    if len(args) < 2:
        raise PipelineError(f"stage function {fn.__name__} must take (ctx, params)")
    hint = stage_hints(fn).get(args[1].name)
    return hint if dataclasses.is_dataclass(hint) else None


def input_params(fn) -> list[InputParam]:
    """The inputs a stage function declares (every parameter after ctx and p)."""
    hints = stage_hints(fn)
    found = []
    for arg in list(inspect.signature(fn).parameters.values())[2:]:
        classes = _output_classes(hints.get(arg.name))
        if not classes or arg.kind in (arg.POSITIONAL_ONLY, arg.VAR_POSITIONAL):
            raise PipelineError(f"stage function {fn.__name__}: parameter {arg.name!r} must be an input "
                                "annotated with an sqs.pipeline.outputs class")
        gathers = arg.kind == arg.VAR_KEYWORD
        found.append(InputParam(arg.name, classes, not gathers and arg.default is arg.empty, gathers))
    return found


def bind(fn, kinds: dict, where: str) -> dict:
    """input name -> the parameter that takes it, for inputs whose producers are of `kinds` (name -> kind).

    Raises PipelineError naming `where` (the pipeline file and the stage) for an extra, missing or wrongly
    kinded input."""
    params = input_params(fn)
    by_name = {p.name: p for p in params if not p.gathers}
    gather = next((p for p in params if p.gathers), None)
    taken, binding = {}, {}
    signature = ", ".join(p.describe() for p in params) or "no inputs"
    for name, kind in kinds.items():
        param = by_name.get(name)
        if param is not None and param.name not in taken:
            if param.reads(kind) is None:
                raise PipelineError(f"{where}.inputs: {name!r} is a {kind} output, but {fn.__name__} takes "
                                    f"{param.describe()} ({signature})")
        else:
            fits = [p for p in by_name.values() if p.name not in taken and p.reads(kind) and p.name not in kinds]
            if len(fits) > 1:
                raise PipelineError(f"{where}.inputs: {name!r} ({kind}) fits {', '.join(p.name for p in fits)} "
                                    f"of {fn.__name__}({signature}): name the input like the parameter")
            param = fits[0] if fits else gather if gather is not None and gather.reads(kind) else None
            if param is None:
                raise PipelineError(f"{where}.inputs: extra input {name!r} ({kind}): {fn.__name__} takes "
                                    f"{signature}")
        if not param.gathers:
            taken[param.name] = name
        binding[name] = param
    missing = [p for p in params if p.required and p.name not in taken]
    if missing:
        raise PipelineError(f"{where}.inputs: missing input {', '.join(p.describe() for p in missing)} "
                            f"({fn.__name__} takes {signature}; given: {', '.join(kinds) or 'none'})")
    return binding


def arguments(fn, inputs: dict, store) -> dict:
    """Keyword arguments for `fn`: each upstream manifest (input name -> manifest) as its parameter's class."""
    binding = bind(fn, {n: m["kind"] for n, m in inputs.items()}, f"stage function {fn.__name__}")
    kwargs = {}
    for name, manifest in inputs.items():
        param = binding[name]
        kwargs[name if param.gathers else param.name] = param.reads(manifest["kind"])(manifest, store)
    return kwargs


def _output_classes(hint) -> tuple:
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    classes = tuple(o for o in options if isinstance(o, type) and issubclass(o, Output))
    others = [o for o in options if o is not type(None) and o not in classes]
    return () if others else classes
