"""The one thing an algorithm hands the training loop: losses, optimizers, target updaters and a policy."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict.nn import TensorDictModule
from torchrl.objectives import LossModule


@dataclass
class Agent:
    """What `algos.<name>.make_agent` returns (contract in docs/interfaces.md).

    The loop sums every ``loss_*`` entry of ``loss_module(batch)``, back-propagates once, steps every optimizer, then
    every target updater, then calls ``on_step(step)``. An agent with its own step (``update(batch)``, returning what
    ``bench.core.loop.update`` returns) replaces that step (e.g. QRL's official order).
    """

    loss_module: LossModule
    optimizers: list[torch.optim.Optimizer]
    policy: TensorDictModule | None = None  # None for a trained part that does not act (e.g. a representation)
    target_updaters: list = field(default_factory=list)
    on_step: Callable[[int], None] | None = None
    update: Callable[[object], tuple] | None = None  # the agent's own gradient step, used by loop.update when set

    def state_dict(self) -> dict:
        return {
            "loss_module": self.loss_module.state_dict(),
            "optimizers": [opt.state_dict() for opt in self.optimizers],
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss_module.load_state_dict(state["loss_module"])
        for opt, opt_state in zip(self.optimizers, state["optimizers"], strict=True):
            opt.load_state_dict(opt_state)
