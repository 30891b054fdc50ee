"""MSG and MSG + HER (algos/msg.py): the ensemble (independent members, batched == 64 separate critics), per-member
targets, the losses against hand formulas, the LCB actor, HER rewards vs the success test, the contract, and
(slow) learning on the tiny maze."""
from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from algos import msg


def _batch(b=16, seed=0, p_reached=0.3):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(b, 4, generator=g),
                       "action": (torch.rand(b, 2, generator=g) * 2 - 1).clamp(-0.99, 0.99),
                       ("next", "observation"): torch.randn(b, 4, generator=g),
                       "goal": torch.randn(b, 4, generator=g),
                       "goal_next_reached": torch.rand(b, 1, generator=g) < p_reached}, [b])


def _agent(algo="msg", profile="smoke", model=None, loss=None):
    cfg = copy.deepcopy((msg.PROFILES if algo == "msg" else msg.HER_PROFILES)[profile])
    cfg["method"] = algo
    cfg["model"].update(model or {})
    cfg["loss"].update(loss or {})
    torch.manual_seed(0)
    return cfg, msg.make_agent(cfg, 4, 4, 2, "cpu")


def _separate_mlp(seed, dims):
    torch.manual_seed(seed)
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


# ---------------------------------------------------------------------------------------------- the ensemble
def test_members_differ_after_init():
    q = msg.EnsembleQ(64, 4, 2, 4, [256, 256, 256])
    for w in q.net.weights:
        flat = w.detach().reshape(64, -1)
        corr = torch.corrcoef(flat)
        off = corr[~torch.eye(64, dtype=torch.bool)]
        # independent draws: correlations ~ N(0, 1/n); 6 sd over ~2000 pairs never trips by chance
        assert off.abs().max() < 6 / flat.shape[1] ** 0.5, "members look like copies of each other"
        assert torch.cdist(flat, flat)[~torch.eye(64, dtype=torch.bool)].min() > 0
        # fan-in uniform init: U(-1/sqrt(in), 1/sqrt(in)) -> std = 1/sqrt(3 in), for every member
        bound = 1 / w.shape[1] ** 0.5
        assert w.abs().max() <= bound and torch.allclose(flat.std(1), torch.full((64,), bound / 3 ** 0.5), rtol=0.15)
    out = q(torch.randn(32, 4), torch.rand(32, 2) * 2 - 1)
    assert out.shape == (64, 32)
    assert (out.std(0) > 1e-3).all()


@pytest.mark.parametrize("impl", ["batched", "loop"])
def test_stacked_ensemble_equals_64_separate_critics(impl):
    dims = [6, 256, 256, 256, 1]
    mlps = [_separate_mlp(100 + k, dims) for k in range(64)]
    ens = msg.EnsembleMLP.from_modules(mlps, impl=impl)
    x_shared = torch.randn(33, 6)
    x_member = torch.randn(64, 33, 6)
    ref_shared = torch.stack([m(x_shared) for m in mlps])
    ref_member = torch.stack([m(x_member[k]) for k, m in enumerate(mlps)])
    out_shared, out_member = ens(x_shared), ens(x_member)
    assert torch.allclose(out_shared, ref_shared, atol=1e-5, rtol=1e-5)
    assert torch.allclose(out_member, ref_member, atol=1e-5, rtol=1e-5)
    # gradients: the same scalar function of both
    cot = torch.randn(64, 33, 1)
    (out_member * cot).sum().backward()
    (ref_member * cot).sum().backward()
    for layer, lin_idx in enumerate([0, 2, 4, 6]):
        g_ref_w = torch.stack([m[lin_idx].weight.grad.t() for m in mlps])
        g_ref_b = torch.stack([m[lin_idx].bias.grad[None] for m in mlps])
        assert torch.allclose(ens.weights[layer].grad, g_ref_w, atol=1e-4, rtol=1e-4)
        assert torch.allclose(ens.biases[layer].grad, g_ref_b, atol=1e-4, rtol=1e-4)


def test_loop_and_batched_forms_agree_on_the_same_weights():
    torch.manual_seed(0)
    a = msg.EnsembleMLP(8, 6, [64, 64], 1, impl="batched")
    b = msg.EnsembleMLP(8, 6, [64, 64], 1, impl="loop")
    b.load_state_dict(a.state_dict())
    x = torch.randn(20, 6)
    assert torch.allclose(a(x), b(x), atol=1e-6)
    x3 = torch.randn(8, 20, 6)
    assert torch.allclose(a(x3), b(x3), atol=1e-6)


# ---------------------------------------------------------------------------------------------- targets
def _target_key(loss):
    return ("net", "weights", "2")


def test_per_member_targets_are_independent():
    _, agent = _agent(model={"num_critics": 8})
    loss = agent.loss_module
    td = _batch(16)
    k = loss.qvalue_network.num_critics
    a_next = torch.rand(k, 16, 2) * 2 - 1
    y0 = loss.td_targets(td, a_next)
    assert y0.shape == (k, 16)
    # y_k = r + γ m Q̄_k(s', a'_k) with member k's own target weights, recomputed by hand
    tp = loss.target_qvalue_network_params
    r = td["goal_next_reached"].float().squeeze(-1)
    for j in range(k):
        h = torch.cat([td["next", "observation"], a_next[j]], -1)
        n_layers = len(tp["net", "weights"].keys())
        for layer in range(n_layers):
            h = h @ tp["net", "weights", str(layer)][j] + tp["net", "biases", str(layer)][j]
            if layer < n_layers - 1:
                h = torch.relu(h)
        assert torch.allclose(y0[j], r + 0.99 * h.squeeze(-1), atol=1e-5)
    # perturb member 3's target weights only -> only row 3 of the targets changes
    with torch.no_grad():
        tp[_target_key(loss)][3] += 0.5
    y1 = loss.td_targets(td, a_next)
    changed = (y1 - y0).abs().amax(-1) > 1e-6
    assert changed.tolist() == [j == 3 for j in range(k)]
    # the online critic's weights are untouched by the target perturbation
    assert not torch.equal(loss.qvalue_network_params[_target_key(loss)], tp[_target_key(loss)])
    # perturb member 5's next action only -> only row 5 changes
    a2 = a_next.clone()
    a2[5] = -a2[5]
    y2 = loss.td_targets(td, a2)
    changed = (y2 - y1).abs().amax(-1) > 1e-6
    assert changed.tolist() == [j == 5 for j in range(k)]


def test_forward_draws_one_next_action_per_member():
    _, agent = _agent(model={"num_critics": 8})
    loss = agent.loss_module
    seen = {}
    orig = loss.td_targets

    def spy(td, next_actions, params=None):
        seen["a"] = next_actions
        return orig(td, next_actions, params)

    loss.td_targets = spy
    loss(_batch(16))
    a = seen["a"]
    assert a.shape == (8, 16, 2)
    assert (a.std(0) > 1e-4).all(), "members must not share one next action"


def test_soft_update_is_per_member_polyak():
    cfg, agent = _agent(model={"num_critics": 8})
    loss = agent.loss_module
    key = _target_key(loss)
    before = loss.target_qvalue_network_params[key].clone()
    with torch.no_grad():
        loss.qvalue_network_params[key].add_(torch.randn_like(before))
    online = loss.qvalue_network_params[key].detach().clone()
    agent.target_updaters[0].step()
    tau = cfg["loss"]["tau"]
    assert torch.allclose(loss.target_qvalue_network_params[key], (1 - tau) * before + tau * online, atol=1e-6)


# ---------------------------------------------------------------------------------------------- losses
def test_td_loss_equals_hand_formula_with_gamma_zero():
    _, agent = _agent(model={"num_critics": 4}, loss={"gamma": 0.0, "cql_alpha": 0.0, "td_weight": "none"})
    loss, td = agent.loss_module, _batch(32)
    out = loss(td)
    q = loss.qvalue_network(td["observation"], td["action"])
    r = td["goal_next_reached"].float().squeeze(-1)
    expected = (0.5 * (q - r).pow(2).mean(-1)).sum()
    assert out["loss_qvalue"].item() == pytest.approx(expected.item(), rel=1e-5)


def test_uniform_td_weights_average_to_unweighted_loss():
    _, agent = _agent(model={"num_critics": 4}, loss={"gamma": 0.0, "cql_alpha": 0.0, "td_weight": "uniform"})
    loss, td = agent.loss_module, _batch(64)
    q = loss.qvalue_network(td["observation"], td["action"]).detach()
    r = td["goal_next_reached"].float().squeeze(-1)
    unweighted = (0.5 * (q - r).pow(2).mean(-1)).sum().item()
    vals = torch.tensor([loss(td)["loss_qvalue"].item() for _ in range(300)])
    assert vals.std() > 0  # the weights are random
    assert vals.mean().item() == pytest.approx(unweighted, rel=0.03)


def test_cql_term_pushes_policy_actions_down_and_data_actions_up():
    _, agent = _agent(model={"num_critics": 4}, loss={"gamma": 0.0, "cql_alpha": 1.0, "td_weight": "none"})
    loss, td = agent.loss_module, _batch(32)
    out = loss(td)
    params = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    g_total = torch.autograd.grad(out["loss_qvalue"], params)
    q = loss.qvalue_network(td["observation"], td["action"])
    r = td["goal_next_reached"].float().squeeze(-1)
    g_td = torch.autograd.grad((0.5 * (q - r).pow(2).mean(-1)).sum(), params)
    g_cql = [a - b for a, b in zip(g_total, g_td)]
    # the CQL gradient is α(∇ mean Q(s,ã) − ∇ mean Q(s,a)): nonzero and, on the last bias, exactly 0 (the bias
    # cancels in the difference of two means)
    assert any(g.abs().max() > 1e-6 for g in g_cql)
    assert g_cql[-1].abs().max() < 1e-6


def test_cql_term_draws_one_policy_action_per_member():
    """jrl msg learning.py: per_critic_loss (vmapped over members, each with its own key) samples the 'v1'
    regulariser's policy action per member."""
    _, agent = _agent(model={"num_critics": 8}, loss={"bc_steps": 0})
    loss = agent.loss_module
    calls = []
    orig = loss.q

    def spy(observation, action, goal=None):
        calls.append(action)
        return orig(observation, action, goal)

    loss.q = spy
    loss(_batch(16))
    data_action, cql_action = calls[0], calls[1]
    assert data_action.shape == (16, 2) and cql_action.shape == (8, 16, 2)
    assert (cql_action.std(0) > 1e-4).all(), "members must not share one CQL action"
    assert not cql_action.requires_grad


def test_alpha_loss_has_the_authors_gradient():
    """jrl msg learning.py alpha_loss_fn: α · stopgrad(−mean log π − H_target), α = exp(log α): the gradient in
    log α is α (H − H_target) with H = −mean log π (the entropy metric)."""
    _, agent = _agent(model={"num_critics": 4}, loss={"bc_steps": 0, "init_alpha": 2.5})
    out = agent.loss_module(_batch(32))
    g = torch.autograd.grad(out["loss_alpha"], agent.loss_module.log_alpha)[0]
    assert g.item() == pytest.approx(2.5 * (out["entropy"].item() - (-2.0)), rel=1e-5)


def test_actor_entropy_term_uses_the_authors_likelihood_of_its_samples():
    """The LCB actor's α·log π(ã) is acme's log_prob of the sample (networks.log_prob(act_dists, acts)): with a
    policy saturated beyond ±0.999 its value is the tail mass, not the pre-tanh density."""
    _, agent = _agent(model={"num_critics": 4}, loss={"bc_steps": 0})
    loss = agent.loss_module
    with torch.no_grad():
        loss.actor_net.mlp[-1].bias[:2] = 20.0  # loc ≈ 20: every sample saturates at +1
    td = _batch(32)
    out = loss(td)
    loc, scale = loss.actor_net(td["observation"], td["goal"])
    edge = torch.tensor(0.999, dtype=torch.float32).atanh().double()
    tail = (torch.distributions.Normal(loc.double(), scale.double()).cdf(-edge).neg().add(1).log()
            - torch.tensor(1e-3).log().double()).sum(-1)
    assert out["entropy"].item() == pytest.approx(-tail.mean().item(), rel=1e-4)


def test_bc_warmup_then_lcb_actor():
    _, agent = _agent(model={"num_critics": 8}, loss={"bc_steps": 3})
    loss, td = agent.loss_module, _batch(32)
    assert loss.bc_phase
    out = loss(td)
    loc, scale = loss.actor_net(td["observation"], td["goal"])
    bc = -msg.TanhGaussian(loc, scale).log_prob(td["action"]).mean()
    assert out["loss_actor"].item() == pytest.approx(bc.item(), rel=1e-6)
    assert out["bc_phase"].item() == 1.0
    assert torch.autograd.grad(out["loss_alpha"], loss.log_alpha)[0].item() == 0.0  # α frozen during BC
    agent.on_step(1)
    agent.on_step(2)
    assert loss.bc_phase  # 2 updates done, the 3rd is still BC
    agent.on_step(3)
    assert not loss.bc_phase
    _, fresh = _agent(model={"num_critics": 8}, loss={"bc_steps": 3})  # a resumed run restores the phase
    fresh.load_state_dict(agent.state_dict())
    assert not fresh.loss_module.bc_phase
    out = loss(td)
    assert out["bc_phase"].item() == 0.0
    assert out["lcb_pi"].item() <= out["q_pi"].item()
    assert torch.autograd.grad(out["loss_alpha"], loss.log_alpha, retain_graph=True)[0].item() != 0.0
    actor_params = list(loss.actor_net.parameters())
    critic_params = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    g_c = torch.autograd.grad(out["loss_actor"], critic_params, allow_unused=True, retain_graph=True)
    assert all(g is None or g.abs().max() == 0 for g in g_c), "the actor loss must not move the critics"
    g_a = torch.autograd.grad(out["loss_actor"], actor_params, allow_unused=True)
    assert any(g is not None and g.abs().max() > 0 for g in g_a)


def test_lower_confidence_bound():
    q = torch.tensor([[0.0, 1.0], [2.0, 1.0]])  # member values for 2 samples: (0, 2) and (1, 1)
    assert msg.lower_confidence_bound(q, -8.0).tolist() == [1.0 - 8.0, 1.0]
    q = torch.randn(64, 100)
    lcb = msg.lower_confidence_bound(q, -8.0)
    assert (lcb <= q.mean(0)).all()
    assert torch.allclose(msg.lower_confidence_bound(q, 0.0), q.mean(0))
    assert torch.allclose(q.mean(0) - lcb, 8.0 * q.std(0, unbiased=False))


def test_lcb_actor_gradient_prefers_low_variance_actions():
    """With β = −8 the actor objective must penalise ensemble disagreement: its gradient through ã equals
    −∇ã[mean_k Q_k + β std_k Q_k] (checked against a direct autograd of that expression)."""
    _, agent = _agent(model={"num_critics": 8})
    loss = agent.loss_module
    td = _batch(8)
    a = (torch.rand(8, 2) * 2 - 1).requires_grad_()
    q = loss.qvalue_network(td["observation"], a)
    lcb = msg.lower_confidence_bound(q, -8.0)
    g = torch.autograd.grad(lcb.sum(), a)[0]
    q2 = loss.qvalue_network(td["observation"], a)
    g_mean = torch.autograd.grad(q2.mean(0).sum(), a, retain_graph=True)[0]
    g_std = torch.autograd.grad(q2.std(0, unbiased=False).sum(), a)[0]
    assert torch.allclose(g, g_mean - 8.0 * g_std, atol=1e-5)


# ---------------------------------------------------------------------------------------------- HER rewards
def _walk_dataset(n_episodes=12, length=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, nxt, act, ep, step, end = [], [], [], [], [], []
    offset = 0
    for e in range(n_episodes):
        xy = torch.rand(2, generator=g) * 3
        vel = torch.zeros(2)
        for t in range(length):
            a = torch.rand(2, generator=g) * 2 - 1
            nvel = 0.8 * vel + 0.2 * a
            nxy = xy + nvel * 0.5
            obs.append(torch.cat([xy, vel]))
            nxt.append(torch.cat([nxy, nvel]))
            act.append(a)
            ep.append(e)
            step.append(t)
            end.append(offset + length - 1)
            xy, vel = nxy, nvel
        offset += length
    n = len(obs)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[torch.tensor(end).unique()] = True
    return TensorDict({"observation": torch.stack(obs), "action": torch.stack(act),
                       "next": {"observation": torch.stack(nxt), "done": done},
                       "episode": torch.tensor(ep), "step": torch.tensor(step), "episode_end": torch.tensor(end),
                       "desired_goal": torch.zeros(n, 2)}, [n])


@pytest.mark.parametrize("reward", ["sparse", "minus_one"])
def test_her_rewards_equal_success_test_on_relabelled_goals(reward):
    from bench.tasks.maze2d import replay
    data = _walk_dataset()
    goals = msg.HER_PROFILES["quick"]["sampler"]["goals"]
    sampler = replay.GoalConditionedSampler(data, goals, batch_size=512, seed=0)
    td = sampler.sample()
    dist = torch.linalg.vector_norm(td["next", "observation"][:, :2] - td["goal"][:, :2], dim=-1)
    success = (dist <= 0.45).float()
    assert 0.02 < success.mean() < 0.98, "the check needs both outcomes"
    r, m = msg.rewards_and_masks(td["goal_next_reached"], reward, terminate_at_goal=True)
    if reward == "sparse":
        assert torch.equal(r, success)
    else:
        assert torch.equal(r, -torch.ones_like(success))
    assert torch.equal(m, 1 - success)
    # and the loss uses exactly those rewards: γ = 0, no CQL, unit weights -> Σ_k ½ mean (Q_k(s,a,g) − r)²
    _, agent = _agent("msg_her", model={"num_critics": 4},
                      loss={"gamma": 0.0, "cql_alpha": 0.0, "td_weight": "none", "reward": reward})
    out = agent.loss_module(td)
    q = agent.loss_module.qvalue_network(td["observation"], td["action"], td["goal"])
    expected_r = success if reward == "sparse" else -torch.ones_like(success)
    assert out["loss_qvalue"].item() == pytest.approx((0.5 * (q - expected_r).pow(2).mean(-1)).sum().item(),
                                                      rel=1e-5)


def test_single_goal_rewards_do_not_terminate():
    hit = torch.tensor([[True], [False]])
    r, m = msg.rewards_and_masks(hit, "sparse", terminate_at_goal=False)
    assert r.tolist() == [1.0, 0.0] and m.tolist() == [1.0, 1.0]
    r, m = msg.rewards_and_masks(hit, "sparse", terminate_at_goal=True)
    assert m.tolist() == [0.0, 1.0]


# ---------------------------------------------------------------------------------------------- contract
def test_profiles_follow_the_contract_and_the_paper():
    for profiles in (msg.PROFILES, msg.HER_PROFILES):
        assert set(profiles) == {"paper", "quick", "smoke"}
        for prof in profiles.values():
            for section in ("train", "sampler", "model", "optim", "loss"):
                assert section in prof
    assert msg.PROFILES["paper"]["sampler"]["goals"] == {"goal": {"kind": "eval_goal"}}
    her_goal = msg.HER_PROFILES["paper"]["sampler"]["goals"]["goal"]
    assert her_goal["kind"] == "mixture" and her_goal["gamma"] == 0.99 and her_goal["p_random"] > 0
    for profiles in (msg.PROFILES, msg.HER_PROFILES):
        for prof in profiles.values():  # jrl msg networks.py: min_scale=1e-2, sample_eval = sample, glorot_also_dist
            assert prof["model"]["min_scale"] == 1e-2 and prof["model"]["eval_action"] == "sample"
        assert profiles["paper"]["model"]["init"] == "authors" and profiles["quick"]["model"]["init"] == "torch"
    for p in (msg.PROFILES["paper"], msg.HER_PROFILES["paper"]):
        assert p["model"]["num_critics"] == 64 and p["model"]["critic_hidden"] == [256, 256, 256]
        assert p["optim"]["critic_lr"] == 3e-4 and p["optim"]["actor_lr"] == 3e-5
        assert p["train"]["batch_size"] == 256 and p["loss"]["gamma"] == 0.99 and p["loss"]["tau"] == 0.005
        assert p["loss"]["beta"] == -8.0 and p["loss"]["cql_alpha"] == 0.1 and p["loss"]["bc_steps"] == 50_000


def test_make_agent_policies():
    _, single = _agent("msg")
    _, her = _agent("msg_her")
    td = _batch(6).select("observation", "goal")
    td2 = td.clone()
    td2["goal"] = td2["goal"] + 3.0
    net_s, net_h = single.loss_module.actor_net, her.loss_module.actor_net
    assert torch.equal(net_s(td["observation"], td["goal"])[0], net_s(td2["observation"], td2["goal"])[0]), \
        "single-goal MSG ignores the goal"
    assert not torch.allclose(net_h(td["observation"], td["goal"])[0], net_h(td2["observation"], td2["goal"])[0]), \
        "MSG + HER conditions on the goal"
    for agent, net in ((single, net_s), (her, net_h)):
        # the authors evaluate with a sample (jrl msg networks.py: sample_eval = params.sample): a seeded sample
        # even under DETERMINISTIC, the same after a reset for the same inputs, another for other inputs
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            agent.policy.module.reset(6)
            a1 = agent.policy(td.clone())["action"]
            a_next = agent.policy(td.clone())["action"]
            agent.policy.module.reset(6)
            a2 = agent.policy(td.clone())["action"]
            agent.policy.module.reset(6)
            a_other = agent.policy(td2.clone())["action"]
        loc, scale = net(td["observation"], td["goal"])
        assert a1.shape == (6, 2) and a1.abs().max() <= 1
        assert torch.equal(a1, a2) and not torch.allclose(a1, a_next) and not torch.allclose(a1, torch.tanh(loc))
        assert not torch.allclose(a_other, a1)
        eps = (torch.atanh(a1) - loc) / scale  # a = tanh(loc + scale·ε)
        assert eps.abs().max() < 6
    with pytest.raises(ValueError):
        msg.make_agent({**msg.PROFILES["smoke"], "method": "crl"}, 4, 4, 2, "cpu")


def test_a_few_updates_run_and_stay_finite():
    for algo in ("msg", "msg_her"):
        _, agent = _agent(algo)
        for step in range(8):
            out = agent.loss_module(_batch(32, seed=step))
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            for opt in agent.optimizers:
                opt.zero_grad()
            total.backward()
            for opt in agent.optimizers:
                opt.step()
            for upd in agent.target_updaters:
                upd.step()
            agent.on_step(step + 1)
        assert all(torch.isfinite(v).all() for v in out.values())
        assert out["bc_phase"].item() == 0.0


# ---------------------------------------------------------------------------------------------- the tiny maze
@pytest.mark.slow
@pytest.mark.parametrize("algo,protocol", [("msg", "single_goal"), ("msg_her", "multi_goal")])
def test_learns_on_tiny_maze_beats_untrained(algo, protocol, umaze_name, tmp_path: Path):
    """The quick profile (shortened) on the session's 30k-step umaze dataset beats the untrained policy."""
    from bench.experiments import maze2d
    common = ["dataset.size=30000", "eval.episodes=100"]
    cfg = maze2d.resolve(algo, "umaze", "quick", 0, common + ["train.steps=5000", "train.eval_every=0"])
    rec = maze2d.run(cfg, tmp_path / f"{algo}.json", quiet=True)
    cfg0 = maze2d.resolve(algo, "umaze", "quick", 0, common + ["train.steps=0", "train.eval_every=0"])
    rec0 = maze2d.run(cfg0, tmp_path / f"{algo}0.json", quiet=True)
    assert rec["status"] == "ok", rec.get("failure")
    trained = rec["metrics"][protocol]["normalized_d4rl"]
    untrained = rec0["metrics"][protocol]["normalized_d4rl"]
    se = rec["metrics"][protocol]["normalized_d4rl_se"] + rec0["metrics"][protocol]["normalized_d4rl_se"]
    assert trained > untrained + 2 * se, (trained, untrained, se)




# ---------------------------------------------------------------------------------------------- the authors' choices
def test_authors_initialisation_glorot_truncated_normal_everywhere():
    """jrl msg networks.py, networks_init_type="glorot_also_dist" (the README's command): every layer of the critics
    and of the actor (its distribution head included) VarianceScaling(1.0, "fan_avg", "truncated_normal"), zero
    biases: std √(2/(fan_in + fan_out)), truncated at 2/0.8796 of it."""
    _, agent = _agent(model={"num_critics": 16, "critic_hidden": [256, 256]})
    ens = agent.loss_module.qvalue_network.net
    for w, b in zip(ens.weights, ens.biases):
        std = (2 / (w.shape[1] + w.shape[2])) ** 0.5
        assert w.std().item() == pytest.approx(std, rel=0.08) and w.abs().max() <= 2 * std / 0.8796 + 1e-6
        assert b.abs().max() == 0
    linears = [m for m in agent.loss_module.actor_net.mlp if isinstance(m, nn.Linear)]
    for layer in linears:
        std = (2 / (layer.in_features + layer.out_features)) ** 0.5
        assert layer.weight.abs().max() <= 2 * std / 0.8796 + 1e-6 and layer.bias.abs().max() == 0
    obs = torch.randn(50, 4)
    loc, scale = agent.loss_module.actor_net(obs, None)
    raw = agent.loss_module.actor_net.mlp(obs)
    assert torch.allclose(scale, nn.functional.softplus(raw[:, 2:]) + 1e-2) and (scale >= 1e-2).all()


def test_sampled_evaluation_is_reproducible_and_differs_from_the_mode():
    """Real maze episodes: the sampled policy gives the same paths for the same evaluation seed whatever ran before
    it (another protocol in between), other paths than tanh(loc)."""
    from bench.tasks.maze2d import evaluate
    from bench.tasks.maze2d.mazes import get_maze
    umaze = get_maze("umaze")
    _, agent = _agent("msg_her")
    first = evaluate.paths(agent.policy, umaze, "multi_goal", 3, seed=4)["paths"]
    evaluate.paths(agent.policy, umaze, "single_goal", 2, seed=9)
    again = evaluate.paths(agent.policy, umaze, "multi_goal", 3, seed=4)["paths"]
    assert (first == again).all(), "the same evaluation seed must give the same episodes"
    mode = msg.make_actor(agent.loss_module.actor_net, eval_action="mode")
    assert not (evaluate.paths(mode, umaze, "multi_goal", 3, seed=4)["paths"] == first).all()
    other = msg.make_actor(agent.loss_module.actor_net, eval_action="sample", seed=1)  # another run seed
    assert not (evaluate.paths(other, umaze, "multi_goal", 3, seed=4)["paths"] == first).all()
