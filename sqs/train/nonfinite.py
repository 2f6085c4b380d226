"""Non-finite values in training: every step's loss terms and gradient norm are checked (NonFiniteGuard), and
weights before they are checkpointed or published (check_finite_weights).

A NaN or infinity fails the run naming the step, the terms and the batch's sample tokens, unless the recipe's
`skip_nonfinite` lets that many steps be skipped (docs/untrusted-input.md).
"""

from __future__ import annotations

import logging

import torch
import torch.distributed as dist
from torch import Tensor

log = logging.getLogger("sqs.train.nonfinite")


class NonFiniteError(FloatingPointError):
    """A loss term or the gradient norm of a training step was NaN or infinite, past what skip_nonfinite allows."""


class NonFiniteGuard:
    """Every step's check of its loss terms and gradient norm (after backward, before the optimiser step).

    `check` returns True when every value is finite. Otherwise the step is skipped (the caller makes no
    optimiser step) while fewer than `allowed` steps have been, and counted in `skipped`; past that it raises
    NonFiniteError naming the run, the step, the terms and the batch's sample tokens. With several workers the
    ranks agree (one all-reduce of a flag), so all of them skip or fail the same step.
    """

    def __init__(self, where: str, allowed: int, world_size: int = 1, device: torch.device | None = None):
        self.where, self.allowed, self.world_size, self.device = where, allowed, world_size, device
        self.skipped = 0

    def check(self, step: int, terms: dict, grad_norm: Tensor, tokens: list[str]) -> bool:
        """step: completed updates before this one (reported 1-based); terms: name -> scalar tensor or None
        (undefined this batch, not checked)."""
        named = {k: v for k, v in terms.items() if v is not None}
        values = torch.stack([v.detach().float().reshape(()) for v in named.values()]
                             + [grad_norm.detach().float().reshape(()).to(next(iter(named.values())).device)])
        bad = ~torch.isfinite(values)
        flag = bad.any().to(torch.int32).reshape(1)
        if self.world_size > 1:
            flag = flag.to(self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if not int(flag.item()):
            return True
        names = list(named) + ["grad_norm"]
        found = {n: v for n, v, b in zip(names, values.tolist(), bad.tolist()) if b}
        what = ", ".join(f"{n} = {v}" for n, v in found.items()) or "a value on another rank"
        if self.skipped >= self.allowed:
            raise NonFiniteError(f"{self.where}: step {step + 1}: non-finite {what}; batch samples {list(tokens)} "
                                 f"(skip_nonfinite = {self.allowed} steps allowed, {self.skipped} skipped)")
        self.skipped += 1
        log.warning("%s: step %d: non-finite %s; batch samples %s; step skipped (%d of %d allowed)", self.where,
                    step + 1, what, list(tokens), self.skipped, self.allowed)
        return False


def check_finite_weights(state: dict, where: str) -> None:
    """Raise NonFiniteError naming the first tensor of the state dict `state` that holds a NaN or infinity:
    such weights are never checkpointed or published."""
    for name, value in state.items():
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise NonFiniteError(f"{where}: weight {name} holds non-finite values; not saved")
