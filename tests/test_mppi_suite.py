"""MPPI with GT dynamics as a suite method: resolved like any method, run by the maze experiment without training."""
import json

import pytest

from bench.core.config import ConfigError
from bench.experiments import maze2d


def test_mppi_run_writes_a_record_and_a_picture(umaze_name, tmp_path):
    cfg = maze2d.resolve("mppi", "umaze", "smoke", 0, ["eval.episodes=2", "planner.cost=geodesic",
                                                        "planner.samples=16", "planner.horizon=16"])
    record = maze2d.run(cfg, tmp_path / "mppi.json", quiet=True)
    assert record["status"] == "ok" and record["train_steps_done"] == 0 and "weights" not in record
    assert set(record["metrics"]) == {"single_goal", "multi_goal"}
    assert record["metrics"]["single_goal"]["episodes"] == 2
    assert (tmp_path / record["pictures"]["rollouts"]).read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "mppi.json").read_text())["metrics"] == record["metrics"]
    # the oracle-cost planner reaches the single goal from these starts (measured: returns 117 and 141 of 300)
    assert min(record["metrics"]["single_goal"]["episode_returns"]) > 50


def test_mppi_config_is_checked():
    with pytest.raises(ConfigError, match="planner.samples=0: must be ≥ 1"):
        maze2d.resolve("mppi", "umaze", "smoke", 0, ["planner.samples=0"])
    with pytest.raises(ConfigError, match="planner.horizon=2.5: expected an integer"):
        maze2d.resolve("mppi", "umaze", "smoke", 0, ["planner.horizon=2.5"])
