"""bench.core.loop, the one training loop, on a tiny least-squares agent: resumes a killed run exactly, sets a
damaged checkpoint aside, stops on the first non-finite step, logs means per interval."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from bench.core import loop
from bench.core.agent import Agent


class LeastSquares(LossModule):
    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(3))

    def forward(self, batch):
        error = batch["x"] @ self.weight - batch["y"]
        return TensorDict({"loss_mse": (error ** 2).mean(), "error_max": error.abs().max().detach()}, [])


def make(seed=0):
    torch.manual_seed(seed)
    module = LeastSquares()
    agent = Agent(loss_module=module, optimizers=[torch.optim.Adam(module.parameters(), lr=0.05)])
    generator = torch.Generator().manual_seed(seed)
    truth = torch.tensor([1.0, -2.0, 0.5])

    def sample():
        x = torch.randn(16, 3, generator=generator)
        return TensorDict({"x": x, "y": x @ truth + 0.1 * torch.randn(16, generator=generator)}, [16])
    return agent, sample, generator


def test_loop_learns_and_logs_interval_means():
    agent, sample, _ = make()
    curve, start = loop.train(agent, sample, 200, label="t", log_every=50, phase="fit", quiet=True)
    assert start == 0 and [p["step"] for p in curve] == [50, 100, 150, 200]
    assert all(p["phase"] == "fit" for p in curve) and curve[-1]["loss_mse"] < 0.05 < curve[0]["loss_mse"]
    assert torch.allclose(agent.loss_module.weight.detach(), torch.tensor([1.0, -2.0, 0.5]), atol=0.1)


@pytest.mark.parametrize("killed_at, resumed_at", [(62, 50), (80, 75)])  # 75: inside a log interval
def test_killed_run_resumes_exactly(tmp_path, killed_at, resumed_at):
    def logged(name):  # every row of the CSV logger's loss file
        return (tmp_path / name / "t" / "scalars" / "loss_mse.csv").read_text().splitlines()

    agent, sample, generator = make()
    reference, _ = loop.train(agent, sample, 100, label="t", log_every=10, quiet=True,
                              logger=loop.make_logger("csv", "t", tmp_path / "reference"))
    expected = agent.loss_module.weight.detach().clone()

    agent, sample, generator = make()
    checkpoint = loop.Checkpoint(tmp_path / "ckpt.pt", 25, "hash-a", generators=[generator])

    def kill(step):
        if step == killed_at:
            raise KeyboardInterrupt
    agent.on_step = kill
    with pytest.raises(KeyboardInterrupt):
        loop.train(agent, sample, 100, label="t", log_every=10, checkpoint=checkpoint, quiet=True,
                   logger=loop.make_logger("csv", "t", tmp_path / "run"))
    with open(tmp_path / "run" / "t" / "scalars" / "loss_mse.csv", "a") as handle:
        handle.write(logged("run")[1] + "\n10")  # step 20 again (an older resume's replay), a row cut by the kill

    agent, sample, generator = make(seed=123)  # a new process: other initial weights and generator state
    checkpoint = loop.Checkpoint(tmp_path / "ckpt.pt", 25, "hash-a", generators=[generator])
    curve, start = loop.train(agent, sample, 100, label="t", log_every=10, checkpoint=checkpoint, quiet=True,
                              logger=loop.make_logger("csv", "t", tmp_path / "run"))
    assert start == resumed_at
    assert torch.equal(agent.loss_module.weight.detach(), expected)
    assert curve == reference
    assert logged("run") == logged("reference")  # each step logged once, with the same value


def test_checkpoint_of_another_config_is_not_resumed(tmp_path):
    agent, sample, generator = make()
    loop.train(agent, sample, 30, label="t", checkpoint=loop.Checkpoint(tmp_path / "c.pt", 10, "a", [generator]),
               quiet=True)
    agent, sample, generator = make()
    _, start = loop.train(agent, sample, 30, label="t",
                          checkpoint=loop.Checkpoint(tmp_path / "c.pt", 10, "b", [generator]), quiet=True)
    assert start == 0


@pytest.mark.parametrize("damage", [b"", b"not a checkpoint", None])
def test_damaged_checkpoint_is_named_set_aside_and_the_run_starts_again(tmp_path, damage):
    agent, sample, generator = make()
    path = tmp_path / "c.pt"
    loop.train(agent, sample, 20, label="t", checkpoint=loop.Checkpoint(path, 10, "a", [generator]), quiet=True)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage is None else damage)
    agent, sample, generator = make()
    with pytest.warns(RuntimeWarning, match=r"c\.pt is unreadable.*c\.pt\.damaged.*step 0"):
        _, start = loop.train(agent, sample, 20, label="t", checkpoint=loop.Checkpoint(path, 10, "a", [generator]),
                              quiet=True)
    assert start == 0 and (tmp_path / "c.pt.damaged").exists()


def test_first_non_finite_step_stops_the_run():
    agent, sample, _ = make()
    forward = agent.loss_module.forward
    calls = {"n": 0}

    def poisoned(batch):
        out = forward(batch)
        calls["n"] += 1
        if calls["n"] > 13:
            out.set("loss_mse", out.get("loss_mse") * float("inf"))
        return out
    agent.loss_module.forward = poisoned
    with pytest.raises(loop.NonFiniteLoss, match="loss_mse is not finite at step 13") as info:
        loop.train(agent, sample, 100, label="t", log_every=20, phase="fit", quiet=True)
    from bench.core.run import failure

    entry = failure(info.value)
    assert info.value.step == entry["step"] == 13 and entry["phase"] == "fit" and entry["cause"] == "run"
