"""No update reads a tensor's value back on the host: on a GPU every such read (``.item()``, ``bool(t)``, ``if t:``)
is a device sync that stalls the stream. Counted on CPU with a dispatch mode, by the op every host read becomes
(``aten._local_scalar_dense``). The one read allowed is Adam's of its own step counter, which torch keeps on the CPU
(``capturable=False``), so it is no device sync."""
from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from bench.core.loop import update
from bench.perf import floor


class HostReads(TorchDispatchMode):
    """Counts host reads of tensors other than ``allowed`` (by identity)."""

    def __init__(self, allowed: set[int]):
        super().__init__()
        self.allowed, self.reads = allowed, 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket in (torch.ops.aten._local_scalar_dense, torch.ops.aten.is_nonzero):
            if not (args and id(args[0]) in self.allowed):
                self.reads += 1
        return func(*args, **(kwargs or {}))


def _step_counters(agent) -> set[int]:
    return {id(state["step"]) for optimizer in agent.optimizers for state in optimizer.state.values()
            if isinstance(state.get("step"), torch.Tensor) and state["step"].device.type == "cpu"}


@pytest.mark.parametrize("method", floor.METHODS)
def test_an_update_reads_nothing_back_on_the_host(method):
    agent, batch, _ = floor.quick_agent(method, profile="smoke")
    update(agent, batch)  # the optimizers' state exists from here on
    with HostReads(_step_counters(agent)) as mode:
        update(agent, batch)
    assert mode.reads == 0, f"{method}: {mode.reads} host read(s) of a tensor in one update"


def test_the_counter_sees_a_host_read():
    with HostReads(set()) as mode:
        x = torch.ones(3)
        if x.sum() > 0:
            pass
        float(x[0])
    assert mode.reads == 2
