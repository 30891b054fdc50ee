"""Goal-conditioned sampling: future goals from the same episode with the right offset law; mixtures; flags."""
import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict

from bench.tasks.maze2d.replay import GoalConditionedSampler


def _indexed_data(lengths):
    """Transitions whose observation x equals the flat *state* index, so a goal reveals where it came from."""
    n = sum(lengths)
    episode = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    starts = torch.tensor(np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    step = torch.arange(n) - starts[episode]
    end = (starts + torch.tensor(lengths) - 1)[episode]
    state_id = torch.arange(n).float() + episode.float()  # episode e's states occupy ids [start+e, end+e+1]
    obs = torch.stack([state_id, torch.zeros(n), torch.zeros(n), torch.zeros(n)], -1)
    next_obs = obs.clone()
    next_obs[:, 0] += 1
    return TensorDict({"observation": obs, "action": torch.zeros(n, 2),
                       "next": {"observation": next_obs, "done": (torch.arange(n) == end).unsqueeze(-1)},
                       "episode": episode, "step": step, "episode_end": end}, batch_size=[n])


def test_future_goals_same_episode_truncated_geometric_offsets():
    gamma = 0.9
    data = _indexed_data([400, 3, 250, 1, 600])
    sampler = GoalConditionedSampler(data, {"goal": {"kind": "future", "gamma": gamma}}, 20_000, seed=0)
    batch = sampler.sample()
    state = batch["observation"][:, 0]
    goal_state = batch["goal"][:, 0]
    offset = (goal_state - state).long()
    assert torch.equal(offset, batch["goal_offset"])
    flat_index = (state - batch["episode"].float()).long()
    remaining = batch["episode_end"] - flat_index  # transitions left after this one in its episode
    # same episode: the goal's state id lies within [state + 1, last state of this episode]
    assert torch.all(offset >= 1)
    assert torch.all(offset <= remaining + 1)
    # far from the episode end, k - 1 ~ Geometric: P(k) = (1 - γ) γ^(k-1)
    free = remaining + 1 > 80
    k = offset[free].numpy()
    counts = np.bincount(k, minlength=31)[1:31]
    expected = (1 - gamma) * gamma ** np.arange(30) * len(k)
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < stats.chi2.ppf(0.999, df=29), chi2
    assert abs(k.mean() - 1 / (1 - gamma)) < 0.3
    # near the end the offset is clipped to the episode's last state, which then collects the geometric tail
    at_end = flat_index == batch["episode_end"]
    assert at_end.sum() > 10 and torch.all(offset[at_end] == 1)
    near = remaining == 4  # 5 states ahead: P(k = 5) = γ^4
    assert abs((offset[near] == 5).float().mean() - gamma ** 4) < 0.12


def test_uniform_future_and_random_goals():
    data = _indexed_data([50, 50, 50, 50])
    sampler = GoalConditionedSampler(data, {"u": {"kind": "future_uniform"}, "r": {"kind": "random"}}, 40_000, seed=1)
    batch = sampler.sample_at(torch.zeros(40_000, dtype=torch.long))  # always the first transition
    k = batch["u_offset"].numpy()
    assert k.min() == 1 and k.max() == 50
    assert stats.chisquare(np.bincount(k)[1:]).pvalue > 1e-3
    random_ids = batch["r"][:, 0].long().numpy()
    assert stats.chisquare(np.bincount(random_ids, minlength=203)[[i for i in range(203) if i % 51 != 50]]).pvalue > 1e-3


def test_mixture_proportions_and_reached_flags():
    data = _indexed_data([300, 300])
    spec = {"kind": "mixture", "p_current": 0.2, "p_future": 0.5, "p_random": 0.3, "gamma": 0.99}
    sampler = GoalConditionedSampler(data, {"g": spec}, 30_000, seed=2, success_radius=0.5)
    batch = sampler.sample()
    delta = batch["g"][:, 0] - batch["observation"][:, 0]
    current = delta == 0
    assert abs(current.float().mean() - 0.2) < 0.02
    assert torch.equal(batch["g_reached"].squeeze(-1), current)  # ids differ by ≥ 1 > radius otherwise
    assert torch.equal(batch["g_next_reached"].squeeze(-1), delta == 1)
    future = (delta >= 1) & (delta <= 300)
    assert 0.45 < future.float().mean() < 0.65  # future draws plus random goals that happen to land ahead


def test_fixed_goal_and_determinism():
    data = _indexed_data([20, 20])
    make = lambda: GoalConditionedSampler(data, {"goal": {"kind": "fixed", "xy": [1.5, -2.0]}}, 64, seed=7)
    a, b = make().sample(), make().sample()
    assert (a == b).all()
    assert torch.all(a["goal"] == torch.tensor([1.5, -2.0, 0.0, 0.0]))


def test_batch_fields_come_from_the_right_rows(umaze_data):
    sampler = GoalConditionedSampler(umaze_data, {"goal": {"kind": "future", "gamma": 0.99}}, 512, seed=0)
    index = torch.randint(len(sampler), (512,))
    batch = sampler.sample_at(index)
    for key in ("observation", "action", ("next", "observation"), ("next", "done"), "episode", "step"):
        assert torch.equal(batch[key], umaze_data[key][index])
    goal_index = index + batch["goal_offset"] - 1
    assert torch.equal(batch["goal"], umaze_data["next", "observation"][goal_index])
    assert torch.equal(umaze_data["episode"][goal_index], batch["episode"])


@pytest.mark.parametrize("spec,match", [
    ({"kind": "futur"}, "valid: future"),
    ({"kind": "future", "gamma": 1.0}, "gamma"),
    ({"kind": "mixture", "p_current": 0.5, "p_future": 0.6, "p_random": 0.0}, "must be 1"),
    ({"kind": "fixed"}, "xy"),
])
def test_bad_goal_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        GoalConditionedSampler(_indexed_data([5]), {"goal": spec}, 4)


@pytest.mark.parametrize("gamma,remaining_states,include_current", [(0.9, 5, False), (0.99, 300, False),
                                                                      (0.99, 40, False), (0.9, 6, True)])
def test_truncated_future_offsets_follow_the_renormalised_law(gamma, remaining_states, include_current):
    """``truncate``: P(k) = γ^(k−k0) (1 − γ) / (1 − γ^m) on k0..R, a χ² test at a fixed seed, short and long rests."""
    length = remaining_states + 20
    data = _indexed_data([length])
    spec = {"kind": "future", "gamma": gamma, "truncate": True, "include_current": include_current}
    sampler = GoalConditionedSampler(data, {"goal": spec}, 1, seed=3)
    index = torch.full((60_000,), length - remaining_states, dtype=torch.long)  # R states ahead, the last included
    k = sampler.sample_at(index)["goal_offset"].numpy()
    first = 0 if include_current else 1
    support = np.arange(first, remaining_states + 1)
    assert k.min() >= first and k.max() <= remaining_states
    law = gamma ** (support - first)
    law /= law.sum()
    counts = np.bincount(k - first, minlength=len(support))
    expected = law * len(k)
    keep = expected >= 5  # pool the sparse tail into one cell
    observed = np.append(counts[keep], counts[~keep].sum())
    wanted = np.append(expected[keep], expected[~keep].sum())
    if wanted[-1] == 0:
        observed, wanted = observed[:-1], wanted[:-1]
    chi2 = ((observed - wanted) ** 2 / wanted).sum()
    assert chi2 < stats.chi2.ppf(0.999, df=len(wanted) - 1), chi2
    # the last state gets its own share only, not the geometric tail the clipped kind piles onto it
    assert abs((k == remaining_states).mean() - law[-1]) < 0.01


def test_truncated_kind_puts_far_less_mass_on_the_last_state_than_clipping():
    data = _indexed_data([60])
    clipped = GoalConditionedSampler(data, {"g": {"kind": "future", "gamma": 0.99}}, 1, seed=0)
    truncated = GoalConditionedSampler(data, {"g": {"kind": "future", "gamma": 0.99, "truncate": True}}, 1, seed=0)
    index = torch.full((20_000,), 10, dtype=torch.long)  # 50 states ahead
    at_last = [(s.sample_at(index)["g_offset"] == 50).float().mean().item() for s in (clipped, truncated)]
    assert at_last[0] == pytest.approx(0.99 ** 49, abs=0.02)  # the clipped tail: P(k ≥ 50) ≈ 0.61
    assert at_last[1] == pytest.approx(0.99 ** 49 * 0.01 / (1 - 0.99 ** 50), abs=0.005)  # ≈ 0.0155


def test_truncate_is_checked():
    data = _indexed_data([10])
    with pytest.raises(ValueError, match="truncate must be true or false"):
        GoalConditionedSampler(data, {"g": {"kind": "future", "truncate": "yes"}}, 1)
    with pytest.raises(ValueError, match="only a 'future' goal has it"):
        GoalConditionedSampler(data, {"g": {"kind": "random", "truncate": True}}, 1)
