"""The value-recovery experiment: the discretised MountainCar against gymnasium's, V* against brute force and its
three properties, the data's checksums, the goal law, the measures against closed forms, a smoke run per method and
its report; ``-m slow``: QRL recovers V* better than Q-learning on a small budget."""
from __future__ import annotations

import itertools
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from bench.core.artifacts import ArtifactError
from bench.tasks.mountaincar import data as mc_data
from bench.tasks.mountaincar import evaluate as mc_eval
from bench.tasks.mountaincar.mdp import GRID, DiscreteMountainCar, continuous_step
from bench.tasks.mountaincar.replay import GoalSampler


@pytest.fixture(scope="module")
def mdp():
    return DiscreteMountainCar(**GRID)


# ------------------------------------------------------------------------------------------------ dynamics
def test_continuous_step_is_gymnasiums_mountaincar_step():
    env = gym.make("MountainCar-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-1.2, 0.6, 300), rng.uniform(-0.07, 0.07, 300)])
    states[:20, 0] = -1.2  # the left wall, where a negative velocity is zeroed
    states[:10, 1] = -0.05
    for (p, v), a in zip(states, rng.integers(3, size=len(states))):
        env.state = np.array([p, v])
        obs, *_ = env.step(int(a))
        ours = continuous_step(np.array([p]), np.array([v]), np.array([a]))
        # numpy's vectorised cos may differ from math.cos in the last bit
        assert np.allclose(np.array(env.state, dtype=np.float64), np.concatenate(ours), atol=1e-15, rtol=1e-13)
        assert np.allclose(obs, np.concatenate(ours).astype(np.float32))


def test_grid_successor_is_three_gym_steps_from_the_centre_snapped(mdp):
    env = gym.make("MountainCar-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for cell in rng.integers(mdp.num_states, size=200):
        for action in range(3):
            env.state = mdp.centres[cell].copy()
            for _ in range(mdp.action_repeat):
                env.step(action)
            assert mdp.successors[cell, action] == mdp.cell(*env.state)


def test_every_cell_reaches_the_hilltop_and_the_start_region_needs_momentum(mdp):
    to_hill = mdp.distance_to_set(mdp.hilltop)
    assert np.isfinite(to_hill).all()
    assert len(mdp.start_cells) == 6 and to_hill[mdp.start_cells].min() == 27 and to_hill[mdp.start_cells].max() == 34
    # driving straight right from the valley floor never gets there: momentum is needed
    cell = int(mdp.cell(-0.525, 0.0))
    for _ in range(mdp.horizon):
        cell = int(mdp.successors[cell, 2])
    assert cell not in set(mdp.hilltop)


# ------------------------------------------------------------------------------------------------ ground truth
def test_optimal_distances_zero_diagonal_triangle_inequality_and_asymmetry():
    small = DiscreteMountainCar(15, 15, 3)
    D = small.optimal_distances.astype(np.float64)
    assert (np.diag(D) == 0).all()
    # d(s, g) <= d(s, m) + d(m, g) for every triple (inf + x = inf keeps it true where a leg is unreachable)
    through = (D[:, :, None] + D[None, :, :]).min(1)
    assert (D <= through).all()
    both = np.isfinite(D) & np.isfinite(D.T)
    assert (D[both] != D.T[both]).mean() > 0.5  # gravity: going there and coming back differ
    # one step per edge: V*(s, succ(s, a)) <= 1, and = 1 unless the action is a self-loop
    rows = np.arange(small.num_states)[:, None]
    assert (D[rows, small.successors] <= 1).all()


def test_optimal_distances_equal_brute_force_search_on_a_tiny_grid():
    tiny = DiscreteMountainCar(5, 5, 3)
    depth = 8
    brute = np.full((tiny.num_states, tiny.num_states), np.inf)
    for start in range(tiny.num_states):
        brute[start, start] = 0
        for length in range(1, depth + 1):
            for actions in itertools.product(range(3), repeat=length):
                cell = start
                for a in actions:
                    cell = tiny.successors[cell, a]
                brute[start, cell] = min(brute[start, cell], length)
    D = tiny.optimal_distances
    assert np.array_equal(np.where(D <= depth, D, np.inf), brute)


def test_optimal_actions_start_shortest_paths(mdp):
    to_hill = mdp.distance_to_set(mdp.hilltop)
    best = mdp.optimal_actions(to_hill)
    for cell in np.flatnonzero(to_hill > 0)[:500]:
        for a in range(3):
            assert best[cell, a] == (to_hill[mdp.successors[cell, a]] == to_hill[cell] - 1)
    assert best[to_hill > 0].any(1).all()


# ------------------------------------------------------------------------------------------------ data
def test_dataset_round_trips_through_minari_and_refuses_a_damaged_file(tmp_path):
    manifest = mc_data.build("smoke", 3, tmp_path, quiet=True)
    flat, loaded = mc_data.load("smoke", 3, tmp_path)
    assert loaded["flat_sha256"] == manifest["flat_sha256"] == mc_data.flat_checksum(flat)
    assert flat.batch_size[0] == 40 * 50
    mdp = DiscreteMountainCar(**GRID)
    assert torch.equal(flat["next", "cell"], torch.as_tensor(mdp.successors)[flat["cell"], flat["action"]])
    again = mc_data.build("smoke", 3, tmp_path / "again", quiet=True)
    assert again["flat_sha256"] == manifest["flat_sha256"]  # deterministic from the seed
    hdf5 = mc_data.hdf5_path(manifest["name"], tmp_path)
    raw = bytearray(hdf5.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    hdf5.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match="sha256|checksum"):
        mc_data.load("smoke", 3, tmp_path)


def test_future_goals_follow_the_truncated_geometric_law(tmp_path):
    mc_data.build("smoke", 0, tmp_path, quiet=True)
    flat, _ = mc_data.load("smoke", 0, tmp_path)
    mdp = DiscreteMountainCar(**GRID)
    gamma, n = 0.9, 40_000
    sampler = GoalSampler(flat, mdp, {"goal": {"kind": "future", "gamma": gamma}}, n, torch.Generator().manual_seed(0))
    index = torch.full((n,), 45)  # step 45 of an episode of 50: R = 5 states left
    counts = np.bincount(sampler.future_offsets(index, gamma).numpy(), minlength=6) / n
    law = np.array([gamma ** (k - 1) for k in range(1, 6)])
    assert counts[0] == 0 and np.allclose(counts[1:], law / law.sum(), atol=0.01)
    goals = sampler.sample()
    future_cells = {int(c) for c in flat["next", "cell"]}
    assert all(int(c) in future_cells for c in goals["goal_cell"])
    with pytest.raises(ValueError, match="p_next"):
        GoalSampler(flat, mdp, {"goal": {"kind": "mixture", "p_next": 0.5, "p_future": 0.6, "p_random": 0.1,
                                         "gamma": 0.9}}, 8, torch.Generator())


# ------------------------------------------------------------------------------------------------ measures
class _ExactReadout:
    """V* itself (``sign = 1``) or its negation, read back as a method's distances."""

    def __init__(self, mdp, sign=1.0):
        self.mdp, self.sign = mdp, sign

    def _cells(self, x):
        x = x.double().numpy()  # back from [−1, 1]² to (position, velocity)
        return self.mdp.cell(x[:, 0] * 0.9 - 0.3, x[:, 1] * 0.07)

    def state_distance(self, s, g):
        D = np.nan_to_num(self.mdp.optimal_distances, posinf=1e3)
        return torch.as_tensor(self.sign * D[np.ix_(self._cells(s), self._cells(g))])

    def action_distance(self, s, g):
        D = np.nan_to_num(self.mdp.optimal_distances, posinf=1e3)
        after = D[:, self._cells(g)][self.mdp.successors[self._cells(s)]]  # [P, 3, Q]
        return torch.as_tensor(self.sign * (1 + after)).transpose(1, 2)

    def distances(self, s, g):
        return self.state_distance(s, g), self.action_distance(s, g)


def test_measures_of_the_exact_value_are_perfect_and_of_its_negation_are_not(mdp):
    goals = np.arange(0, mdp.num_states, 97)
    exact = mc_eval.pair_measures(_ExactReadout(mdp), mdp, goals)
    assert exact["spearman"] == pytest.approx(1.0) and exact["affine_rmse"] == pytest.approx(0.0, abs=1e-6)
    assert exact["greedy_optimal"] == 1.0 and 0 < exact["chance"] < 1
    hill, arrays = mc_eval.hilltop_measures(_ExactReadout(mdp), mdp)
    assert hill["success"] == 100.0 and hill["steps_mean"] == pytest.approx(hill["optimal_steps_mean"])
    assert hill["spearman"] == pytest.approx(1.0)
    wrong = mc_eval.pair_measures(_ExactReadout(mdp, -1.0), mdp, goals)
    assert wrong["spearman"] == pytest.approx(-1.0) and wrong["greedy_optimal"] < exact["chance"]
    assert mc_eval.hilltop_measures(_ExactReadout(mdp, -1.0), mdp)[0]["success"] == 0.0


@pytest.mark.parametrize("method", ["mc_qrl", "mc_qlearning", "mc_qlearning_quasimetric", "mc_crl",
                                    "mc_crl_quasimetric"])
def test_every_readout_equals_the_critic_read_pair_by_pair(method):
    """The readouts' all-pairs forms (one IQE sort per source) against the critic evaluated on each pair."""
    from algos import registry
    from bench.experiments import value_recovery
    torch.manual_seed(0)
    spec = registry.get(method)
    agent = spec.hook("make_value_agent")(spec.profile_table()["smoke"], 2, 3, "cpu")
    readout = value_recovery.readout(method, agent)
    s, g = torch.rand(6, 2) * 2 - 1, torch.rand(4, 2) * 2 - 1
    state, action = readout.distances(s, g)
    assert state.shape == (6, 4) and action.shape == (6, 4, 3)
    for i, j in itertools.product(range(6), range(4)):
        one_state, one_action = readout.distances(s[i:i + 1], g[j:j + 1])
        torch.testing.assert_close(state[i, j], one_state[0, 0])
        torch.testing.assert_close(action[i, j], one_action[0, 0])


def test_affine_fit_recovers_a_scaled_distance():
    truth = np.arange(1.0, 50.0)
    rmse, r2 = mc_eval.affine_fit(3.0 * truth + 7.0, truth)
    assert rmse == pytest.approx(0.0, abs=1e-9) and r2 == pytest.approx(1.0)
    unrelated = np.random.default_rng(0).permutation(truth)
    rmse, r2 = mc_eval.affine_fit(unrelated, truth)
    assert rmse > 0.9 * truth.std() and r2 < 0.1


# ------------------------------------------------------------------------------------------------ runs + report
def test_smoke_run_of_every_method_writes_a_record_and_the_report_draws_it(tmp_path, monkeypatch):
    from bench.experiments import value_recovery as vr
    from bench.report import build
    from bench.suites.suite import record_path

    monkeypatch.setenv("GCRL_DATASETS", str(tmp_path / "datasets"))
    mc_data.ensure("smoke", 0, quiet=True)
    from algos import registry
    from bench.suites.runner import deviations_of

    for method in registry.of_suite(vr.SUITE):
        cfg = vr.resolve(method, "mountaincar", "smoke", 0, ["train.steps=10"])
        path = record_path(tmp_path, "value_recovery", method, "mountaincar", "smoke", 0)
        rec = vr.run(cfg, path, quiet=True)
        assert rec["status"] == "ok", rec["failure"]
        m = rec["metrics"]["value_recovery"]
        assert -1 <= m["spearman"] <= 1 and 0 <= m["greedy_optimal"] <= 1 and m["pairs"] > 0
        assert len(rec["arrays"]["hilltop"]["learned"]) == 51 * 51
        assert rec["curve"][-1]["step"] == 10
        rec["runner"] = {"deviations": deviations_of(method),
                         "setting_differences": vr.deviations_data.to_dicts(vr.DIFFERENCES)}
        path.write_text(json.dumps(rec))
    out = build.generate("value_recovery", tmp_path)
    text = out["markdown"].read_text()
    assert "smoke profile" in text and "Contrastive RL + Quasimetric" in text
    assert text.count("| value | paper value | why |") >= 5 and "No run of it records" not in text
    for name in ("value_heatmaps.png", "spearman_curves.png", "greedy_paths.png"):
        assert (tmp_path / "figures" / "value_recovery" / "smoke" / name).stat().st_size > 10_000


def test_bad_input_is_one_line_before_any_work():
    from bench.experiments import value_recovery as vr

    with pytest.raises(ValueError, match="unknown method 'qrl' of suite value_recovery; valid: mc_qrl"):
        vr.resolve("qrl", "mountaincar", "quick")
    with pytest.raises(ValueError, match="column 'umaze'"):
        vr.resolve("mc_qrl", "umaze", "quick")
    with pytest.raises(Exception, match="train.steps=0"):
        vr.resolve("mc_qrl", "mountaincar", "quick", 0, ["train.steps=0"])


@pytest.mark.slow
def test_qrl_ranks_pairs_better_than_q_learning_early_in_training(tmp_path, monkeypatch):
    """At 4,000 steps (quick widths, seed 0) QRL's Spearman ρ with V* was 0.285 and Q-learning's 0.071 (the curve
    points of their quick runs over the curve's 64 goal cells); by 10,000 steps Q-learning is ahead (0.325 against
    0.277 over all pairs, results/value_recovery.md). This checks the early ordering, not the final one."""
    from bench.experiments import value_recovery as vr

    monkeypatch.setenv("GCRL_DATASETS", str(tmp_path / "datasets"))
    mc_data.ensure("quick", 0, quiet=True)
    rho = {}
    for method in ("mc_qrl", "mc_qlearning"):
        cfg = vr.resolve(method, "mountaincar", "quick", 0, ["train.steps=4000", "eval.measure_goals=64"])
        rec = vr.run(cfg, tmp_path / f"{method}.json", quiet=True)
        assert rec["status"] == "ok", rec["failure"]
        rho[method] = rec["metrics"]["value_recovery"]["spearman"]
    assert rho["mc_qrl"] > rho["mc_qlearning"] + 0.1, rho
