r"""MSG — Model Standard-deviation Gradients (Ghasemipour, Gu, Nachum, NeurIPS 2022), and MSG + HER.

MSG is an offline actor-critic with CQL-regularised critics: a large ensemble of independently trained Q-functions,
each with its own target and its own next action, and an actor that maximises a pessimistic lower confidence bound
(ensemble mean minus a multiple of the ensemble std). Two configurations in one module (``algos/__init__.py``):
``"msg": PROFILES`` and ``"msg_her": HER_PROFILES``. Measurements and results: docs/methods/msg.md.

Ensemble of K independently initialised Q-networks ``Q_k`` (K = 64), each with its **own** EMA target ``Q̄_k``
(Polyak τ = 0.005, TorchRL ``SoftUpdate``) and its **own** next action ``a'_k ~ π(·|s')``::

    y_k      = r + γ · m · Q̄_k(s', a'_k)                       (no entropy term in the target; y is detached)
    L_TD     = Σ_k 0.5 · mean_b[ w_kb · (Q_k(s_b, a_b) − y_kb)² ],   w_kb ~ U(0, 2) (``loss.td_weight="uniform"``)
    L_CQL    = α_cql · Σ_k ( mean_b Q_k(s_b, ã_kb) − mean_b Q_k(s_b, a_b) ),   ã_k ~ π(·|s) detached, one per member,
               α_cql = 0.1 (jrl's behavior_regularization_type "v1", num_cql_actions = 1)
    L_critic = L_TD + L_CQL
    (members are summed, so member k's gradient is exactly that of a standalone critic; Adam makes the 1/K of a
    plain mean irrelevant)

Actor, steps < ``loss.bc_steps`` (BC warm-up, 50k in the paper)::

    L_π = − mean_b log π(a_b | s_b)
afterwards (lower confidence bound, population std over the ensemble, β = −8)::

    LCB(s, ã) = mean_k Q_k(s, ã) + β · std_k Q_k(s, ã)
    L_π       = mean_b[ α · log π(ã_b | s_b) − LCB(s_b, ã_b) ],   ã = rsample (critic parameters detached)
SAC-adaptive entropy temperature (after the warm-up; frozen during BC as in the authors' learner, whose α step is
skipped while ``in_initial_bc_iters``)::

    L_α = α · stopgrad(− mean_b log π(ã_b | s_b) − H_target),   α = exp(log α),   H_target = −|A|

log π is acme's tanh-Gaussian likelihood (``algos.nets.clipped_tanh_normal_log_prob``: density for |a_i| < 0.999,
the log of the Gaussian mass beyond ±atanh(0.999) per unit width for saturated actions), for the BC data actions and
the actor's own samples alike (jrl calls ``networks.log_prob`` on both); scale = softplus(x) + ``model.min_scale``.
Evaluation action (``model.eval_action = "sample"``): a sample of π, drawn from the policy's own generator, seeded
from the run seed and each evaluation batch's observations and goals (``algos.nets.SeededSamplePolicy``);
``"mode"`` acts with tanh(loc).

Rewards / masks (``loss.reward``, ``loss.terminate_at_goal``), from the sampler's ``goal_next_reached``:
``"sparse"``: r = 1[goal reached at s'], m = 1 − 1[reached at s'] if terminate_at_goal else 1;
``"minus_one"``: r = −1 every step, m = 1 − 1[reached at s'] (always terminates at the goal).
``("next","done")`` marks a dataset episode split (a goal switch / stream end): a truncation, not a termination,
so it never zeroes the mask.

MSG (``PROFILES``): Q(s,a), π(a|s); the goal is the maze's single evaluation goal (goal spec ``{"kind": "eval_goal"}``,
turned into ``{"kind": "fixed", "xy": ...}`` by the loop) and the reward is its sparse task reward.
The policy still reads ``goal`` (the interface contract) but ignores it.
MSG + HER (``HER_PROFILES``): Q(s,a,g), π(a|s,g) with hindsight goals from the sampler's mixture spec
(current / geometric-0.99 future / random dataset states; ratios configurable); g enters the networks through
``model.goal_dims`` (xy by default).

The ensemble is ONE module with stacked weights (``EnsembleMLP``: one ``torch.baddbmm`` per layer for all members);
a Python loop over the same stacked weights (unbound once per call) is the alternative (``model.ensemble_impl``:
"batched" | "loop" | "auto"; "auto" picks ``ENSEMBLE_IMPL_BY_DEVICE``: the loop on CPU, where ``make perf`` measured
it faster, and batched on CUDA, the standard GPU form; docs/methods/msg.md). ``model.autocast``: None (fp32) or
"bf16"; ``loss.bc_steps``: length of the BC warm-up.

Deviations (authors' code: google-research ``jrl/`` — ``agents/msg/learning.py``, ``networks.py``, ``config.py``,
``__init__.py``, ``README.md`` (the deep-ensembles command), ``data/d4rl.py``; acme ``jax/networks/distributional.py``;
the side-by-side reading is in docs/methods/msg.md):

[deviations]
"""
from __future__ import annotations

import math
from copy import deepcopy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from torch import nn
from torchrl.objectives import LossModule
from torchrl.objectives.utils import SoftUpdate

from algos.nets import (  # noqa: F401  (re-exported: tests and callers use algos.msg.<name>)
    ENSEMBLE_IMPL_BY_DEVICE, ActorNet, EnsembleMLP, TanhGaussian, _autocast, _goal_index, make_actor, resolve_impl,
)
from bench.core.agent import Agent
from bench.core import deviations

_ROWS = deviations.rows(
    ('``train.steps = 1,000,000`` (paper)',
     '2.2 M (D4RL AntMaze)',
     "Maze2D datasets are 1M transitions, so 1M is the suite's paper-scale budget; set 2_200_000 to match."),
    ('``model.num_critics = 8`` (quick; smoke 4; paper keeps 64)',
     '64',
     'CPU budget: 64 critics leave too few updates in a ~10-min run on one thread (docs/methods/msg.md).'),
    ('``train.steps = 15,000`` (quick) / ``20`` (smoke)',
     '2.2 M',
     '~10 min on one CPU thread with sampling and evaluation / seconds.'),
    ('``model.critic_hidden = model.actor_hidden = (256, 256)`` (quick)',
     '(256, 256, 256)',
     'CPU budget: half the per-update time of 256 × 3.'),
    ('``loss.tau = 0.05`` (quick)',
     '0.005',
     "A sparse reward must travel the goal's horizon through the EMA target, too slowly at τ = 0.005 in a short "
     'run (docs/methods/msg.md).'),
    ('``loss.bc_steps = 1,500`` (quick) / ``5`` (smoke)',
     '50,000',
     "Warm-up scaled with the budget (10 % of the run; the paper's is 2.3 %)."),
    ('``model.autocast = None`` (fp32, all profiles)',
     'fp32',
     'bf16 autocast ("bf16") is available but measured slower on this CPU (docs/methods/msg.md).'),
    ('``loss.init_alpha = 1.0``, ``optim.alpha_lr = 3e-4``, H_target = −|A|, L_α = α·stopgrad(−log π − H), frozen'
     ' during BC',
     'the same: ``learning.py`` (log α = 0, ``optax.adam(3e-4)``, ``alpha_loss_fn``, the α step skipped while '
     '``in_initial_bc_iters``), ``__init__.py`` (``target_entropy_from_env_spec``)',
     'As the authors.'),
    ('``optim.alpha_lr = 3e-3`` (quick)',
     '3e-4',
     'At 3e-4 log α moves too slowly for a 15k-step run (docs/methods/msg.md).'),
    ('``optim.actor_lr = 3e-4`` (quick)',
     '3e-5',
     "At 3e-5 a short run's actor stays at its BC initialisation (docs/methods/msg.md)."),
    ('``loss.td_weight = "uniform"`` (w ~ U(0, 2))',
     'U(0, 2)',
     'As published; "none" gives w ≡ 1 (the authors report no difference).'),
    ('member reduction: Σ_k of per-member means',
     'per-member losses',
     'Each member gets the gradient of a standalone critic; with Adam a 1/K factor would not matter.'),
    ('value target: hand-written y_k',
     'TorchRL TD0 estimator',
     "TD0's estimator takes one next action per sample; MSG needs one per member."),
    ("distribution: ``TanhGaussian`` (``algos.nets``, acme's ``TanhTransformedDistribution``), scale = "
     'softplus(x) + ``model.min_scale = 1e-2``',
     '``networks.py``: ``NormalTanhDistribution(min_scale=1e-2)``; ``log_prob`` with the tail mass beyond ±0.999',
     'As the authors; own class because torchrl 0.15 ``TanhNormal`` host-syncs at every construction.'),
    ('``model.init = "torch"`` (quick: ``nn.Linear``\'s U(±1/√fan_in) weights and biases)',
     'Glorot truncated normal',
     "Measured: the quick run shortened to 5,000 steps on the 30k umaze set (tests/test_msg.py's slow check, seed"
     " 0) learned nothing with the authors' init (single-goal −17.3, 0 % success, against 3.4 untrained) and "
     "learned with ``nn.Linear``'s (55.9, 97 %); commands in docs/methods/msg.md."),
    ('``model.init = "authors"`` (paper, smoke): every layer (critics, actor, its head) Glorot truncated normal, '
     'biases zero; members independent',
     '``networks_init_type = "glorot_also_dist"`` (README command and ``config.py`` default): '
     '``VarianceScaling(1.0, "fan_avg", "truncated_normal")``, ``b_init = zeros``',
     'As the authors; ``"torch"`` (``nn.Linear``\'s default) is the former initialisation.'),
    ('``model.eval_action = "sample"``: a seeded sample of π',
     '``networks.py``: ``sample_eval = params.sample(seed=key)`` (the ``mode()`` line is commented out)',
     "As the authors' law; the noise comes from a torch generator seeded from the run seed and each batch's "
     'inputs, not from JAX keys, so the draws differ and the episodes are reproducible from the record.'),
    ('CQL policy action: one per member',
     '``learning.py`` ``per_critic_loss`` (vmapped over members, each with its own key)',
     'As the authors.'),
    ('one critic per member (no double Q)',
     '``use_double_q=False`` (README command; True only for the locomotion tasks)',
     'As the authors.'),
    ('batches: drawn uniformly with replacement',
     '``data/d4rl.py``: ``shuffle(N).repeat().batch(256)`` (shuffled epochs)',
     "The suite's one sampler; same marginal."),
    ('one backward, then every optimizer steps',
     "``learning.py`` ``_full_update_step``: critics from the state's actor, actor from the state's critics "
     "(before their step), α from the actor step's log π",
     'The same update.'),
)
_HER_ROWS = deviations.rows(
    ('``model.goal_dims = [0, 1]`` (xy; HER)', 'n/a', 'Eval goals are [gx, gy, 0, 0]; xy matches the success test.'),
    ('``loss.reward = "sparse"``, ``loss.terminate_at_goal = True`` (HER)',
     'none (jrl is not goal-conditioned)',
     'Q = discounted probability of reaching g; "minus_one" is the alternative.'),
    ('goal mixture (HER): ``sampler.goals.goal`` current 0.1, future 0.6 (geometric γ = 0.99, clipped to the '
     "episode's end), random 0.3",
     "none: jrl has no goal relabelling (``data/d4rl.py`` feeds shuffled (s, a, r, s') tuples; nothing in "
     "``agents/msg`` reads a goal), and the QRL authors' code (quasimetric-rl) has no MSG",
     "Both codes are silent; OGBench's mixture (its ``GCDataset`` clips the future offset) is kept. Configurable "
     'via ``sampler.goals.goal.*``; the mixture has no truncated form in the sampler.'),
)
DEVIATIONS = {"msg": _ROWS, "msg_her": _ROWS + _HER_ROWS}
__doc__ = deviations.docstring(__doc__, DEVIATIONS)


# ----------------------------------------------------------------------------------------------------------------
# MSG critic and loss
# ----------------------------------------------------------------------------------------------------------------
class EnsembleQ(nn.Module):
    """Q_k(s, a[, g_sel]) for k = 1..K → ``[K, B]``. ``a`` may be ``[B, A]`` (shared) or ``[K, B, A]`` (per member)."""

    def __init__(self, num_critics, obs_dim, act_dim, goal_dim, hidden, goal_dims=None, use_goal=False,
                 impl="batched", device=None, init="torch"):
        super().__init__()
        self.use_goal = use_goal
        self.register_buffer("goal_idx", _goal_index(goal_dims, device) if use_goal and goal_dims is not None else None)
        g_in = (len(goal_dims) if goal_dims is not None else goal_dim) if use_goal else 0
        self.net = EnsembleMLP(num_critics, obs_dim + act_dim + g_in, hidden, 1, impl=impl, device=device, init=init)

    @property
    def num_critics(self) -> int:
        return self.net.num_members

    def forward(self, observation, action, goal=None):
        parts = [observation, action]
        if self.use_goal:
            parts.append(goal if self.goal_idx is None else goal.index_select(-1, self.goal_idx))
        if action.dim() == 3:  # per-member actions: broadcast the rest
            k = action.shape[0]
            parts = [p if p.dim() == 3 else p.unsqueeze(0).expand(k, *p.shape) for p in parts]
        return self.net(torch.cat(parts, -1)).squeeze(-1)


def rewards_and_masks(next_reached: torch.Tensor, reward: str, terminate_at_goal: bool):
    """(r, m), each ``[B]`` float, from ``goal_next_reached`` ``[B, 1]`` bool (see the module docstring)."""
    hit = next_reached.reshape(-1).to(torch.float32)
    if reward == "sparse":
        return hit, (1.0 - hit) if terminate_at_goal else torch.ones_like(hit)
    if reward == "minus_one":
        return -torch.ones_like(hit), 1.0 - hit
    raise ValueError(f"loss.reward must be 'sparse' or 'minus_one', got {reward!r}")


def lower_confidence_bound(q: torch.Tensor, beta: float) -> torch.Tensor:
    """LCB = mean_k Q_k + β · std_k Q_k over the ensemble dim 0 (population std); ≤ the mean for β ≤ 0."""
    return q.mean(0) + beta * q.std(0, unbiased=False)


def _restore_bc_phase(module, incompatible_keys) -> None:
    module.bc_phase = bool(module._bc_flag.item() > 0.5)  # once per checkpoint load, not in the hot path


class MSGLoss(LossModule):
    """MSG's losses (equations in the module docstring). Outputs ``loss_qvalue`` (TD + CQL), ``loss_actor``,
    ``loss_alpha`` and detached metrics. The critic ensemble is converted to functional with target parameters, so
    TorchRL's ``SoftUpdate`` keeps one EMA target per member (the stacked weights are updated element-wise)."""

    qvalue_network: EnsembleQ
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(self, actor_net: ActorNet, qvalue: EnsembleQ, *, gamma=0.99, cql_alpha=0.1, beta=-8.0,
                 td_weight="uniform", bc_steps=50_000, target_entropy=None, init_alpha=1.0, reward="sparse",
                 terminate_at_goal=False, goal_key="goal", autocast=None, act_dim=2):
        super().__init__()
        self.actor_net = actor_net
        self.convert_to_functional(qvalue, "qvalue_network", create_target_params=True)
        device = next(qvalue.parameters()).device
        self.gamma, self.cql_alpha, self.beta = float(gamma), float(cql_alpha), float(beta)
        if td_weight not in ("uniform", "none"):
            raise ValueError(f"loss.td_weight must be 'uniform' or 'none', got {td_weight!r}")
        self.td_weight, self.reward, self.terminate_at_goal = td_weight, reward, bool(terminate_at_goal)
        self.bc_steps = int(bc_steps)
        self.bc_phase = self.bc_steps > 0
        # the phase as a buffer too: logged without a sync, and restored from checkpoints (state_dict) by the hook
        self.register_buffer("_bc_flag", torch.tensor(float(self.bc_phase), device=device))
        self.register_load_state_dict_post_hook(_restore_bc_phase)
        self.target_entropy = float(-act_dim if target_entropy is None else target_entropy)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(init_alpha), device=device))
        self.goal_key, self.autocast = goal_key, autocast

    def on_step(self, steps_done: int) -> None:
        """Called by the loop after each update with the number of updates done so far (bench/core/loop.py passes
        ``step + 1``): the next update is BC while ``steps_done < bc_steps``, so exactly ``bc_steps`` BC updates."""
        phase = steps_done < self.bc_steps
        if phase != self.bc_phase:
            self.bc_phase = phase
            self._bc_flag.fill_(float(phase))

    def q(self, observation, action, goal=None):
        return self.qvalue_network(observation, action, goal)

    def td_targets(self, td: TensorDictBase, next_actions: torch.Tensor, params=None) -> torch.Tensor:
        """y_k = r + γ·m·Q̄_k(s', a'_k) → ``[K, B]``, using ``params`` (default: the EMA target parameters)."""
        params = self.target_qvalue_network_params if params is None else params
        r, m = rewards_and_masks(td[f"{self.goal_key}_next_reached"], self.reward, self.terminate_at_goal)
        with torch.no_grad(), params.to_module(self.qvalue_network):
            q_next = self.qvalue_network(td["next", "observation"], next_actions, td.get(self.goal_key, None))
        return (r + self.gamma * m * q_next.float()).detach()

    def forward(self, td: TensorDictBase) -> TensorDict:
        obs, act, nobs = td["observation"], td["action"], td["next", "observation"]
        goal = td.get(self.goal_key, None)
        k = self.qvalue_network.num_critics
        device = obs.device
        with _autocast(device, self.autocast):
            loc, scale = self.actor_net(obs, goal)
            dist = TanhGaussian(loc.float(), scale.float())
            a_pi = dist.rsample()
            logp_pi = dist.log_prob(a_pi)  # the authors' (acme's) log_prob of the sample: tail mass beyond ±0.999
            with torch.no_grad():
                nloc, nscale = self.actor_net(nobs, goal)
                a_next = TanhGaussian(nloc.float(), nscale.float()).sample((k,))  # [K, B, A]: one per member
                a_cql = dist.sample((k,))  # [K, B, A]: the CQL term's policy action, one per member
            y = self.td_targets(td, a_next)
            q_data = self.q(obs, act, goal).float()  # [K, B]
            if self.td_weight == "uniform":
                w = torch.rand(q_data.shape, device=device, generator=None) * 2.0
                td_err = 0.5 * (w * (q_data - y).pow(2)).mean(-1)
            else:
                td_err = 0.5 * (q_data - y).pow(2).mean(-1)
            q_pi_c = self.q(obs, a_cql, goal).float()
            cql = self.cql_alpha * (q_pi_c.mean(-1) - q_data.mean(-1))
            loss_q = (td_err + cql).sum()
            alpha = self.log_alpha.detach().exp()
            if self.bc_phase:
                loss_actor = -dist.log_prob(act).mean()
                q_pi = q_pi_c.detach()
            else:
                with self.qvalue_network_params.detach().to_module(self.qvalue_network):
                    q_pi = self.q(obs, a_pi, goal).float()
                loss_actor = (alpha * logp_pi - lower_confidence_bound(q_pi, self.beta)).mean()
            lcb = lower_confidence_bound(q_pi.detach(), self.beta)
            # the authors' form: α · stopgrad(−log π − H_target), α = exp(log α) (gradient α·(−log π − H) in log α)
            loss_alpha = (self.log_alpha.exp() * (-(logp_pi.detach() + self.target_entropy))).mean()
            if self.bc_phase:  # the temperature belongs to the LCB actor: frozen (zero gradient) during BC
                loss_alpha = loss_alpha * 0.0
        return TensorDict(
            {
                "loss_qvalue": loss_q,
                "loss_actor": loss_actor,
                "loss_alpha": loss_alpha,
                "td_error": td_err.mean().detach(),
                "cql_gap": (cql.mean() / max(self.cql_alpha, 1e-12)).detach(),
                "q_data": q_data.mean().detach(),
                "q_std": q_data.std(0, unbiased=False).mean().detach(),
                "lcb_pi": lcb.mean(),
                "q_pi": q_pi.detach().mean(),
                "target_mean": y.mean().detach(),
                "alpha": alpha,
                "entropy": -logp_pi.mean().detach(),
                "bc_phase": self._bc_flag.clone(),
            },
            batch_size=[],
        )


# ----------------------------------------------------------------------------------------------------------------
# Profiles and the factory
# ----------------------------------------------------------------------------------------------------------------
# model.init → the scheme of every layer (algos.nets.INIT_SCHEMES). "authors" = jrl msg networks.py with the
# README's networks_init_type="glorot_also_dist": VarianceScaling(1.0, "fan_avg", "truncated_normal") for the actor's
# hidden layers, its NormalTanhDistribution head and every critic layer, biases zero.
INITS = {"authors": "glorot_normal", "torch": "torch"}


def _profile(*, steps, batch, eval_every, log_every, goals, num_critics, hidden, bc_steps, autocast, goal_dims,
             reward, terminate_at_goal, impl="auto", actor_lr=3e-5, alpha_lr=3e-4, tau=0.005, init="authors"):
    return {
        "train": {"steps": steps, "batch_size": batch, "eval_every": eval_every, "log_every": log_every},
        "sampler": {"goals": goals},
        "model": {"num_critics": num_critics, "critic_hidden": list(hidden), "actor_hidden": list(hidden),
                  "goal_dims": goal_dims, "ensemble_impl": impl, "autocast": autocast, "init": init,
                  "min_scale": 1e-2, "eval_action": "sample"},
        "optim": {"critic_lr": 3e-4, "actor_lr": actor_lr, "alpha_lr": alpha_lr},
        "loss": {"gamma": 0.99, "tau": tau, "cql_alpha": 0.1, "beta": -8.0, "td_weight": "uniform",
                 "bc_steps": bc_steps, "target_entropy": None, "init_alpha": 1.0, "reward": reward,
                 "terminate_at_goal": terminate_at_goal},
    }


_SINGLE_GOAL = {"goal": {"kind": "eval_goal"}}
_HER_GOALS = {"goal": {"kind": "mixture", "p_current": 0.1, "p_future": 0.6, "p_random": 0.3, "gamma": 0.99}}

# settings that change how the kept policy acts, not what it learned: ``bench eval --set model.eval_action=mode``
PROFILES = {
    "paper": _profile(steps=1_000_000, batch=256, eval_every=50_000, log_every=1000, goals=_SINGLE_GOAL,
                      num_critics=64, hidden=(256, 256, 256), bc_steps=50_000, autocast=None, goal_dims=None,
                      reward="sparse", terminate_at_goal=False),
    "quick": _profile(steps=15_000, batch=256, eval_every=5_000, log_every=250, goals=_SINGLE_GOAL,
                      num_critics=8, hidden=(256, 256), bc_steps=1_500, autocast=None, goal_dims=None,
                      reward="sparse", terminate_at_goal=False, actor_lr=3e-4, alpha_lr=3e-3, tau=0.05, init="torch"),
    "smoke": _profile(steps=20, batch=32, eval_every=10, log_every=5, goals=_SINGLE_GOAL,
                      num_critics=4, hidden=(32, 32), bc_steps=5, autocast=None, goal_dims=None,
                      reward="sparse", terminate_at_goal=False),
}
HER_PROFILES = deepcopy(PROFILES)
for _p in HER_PROFILES.values():
    _p["sampler"]["goals"] = deepcopy(_HER_GOALS)
    _p["model"]["goal_dims"] = [0, 1]
    _p["loss"]["terminate_at_goal"] = True


def make_agent(cfg: dict, obs_dim: int, goal_dim: int, act_dim: int, device) -> Agent:
    """MSG (``cfg["method"] == "msg"``) or MSG + HER (``"msg_her"``) from the profile sections of ``cfg``."""
    method = cfg.get("method", "msg")
    if method not in ("msg", "msg_her"):
        raise ValueError(f"algos.msg builds 'msg' or 'msg_her', got {method!r}")
    device = torch.device(device)
    model, optim, loss_cfg = cfg["model"], cfg["optim"], cfg["loss"]
    use_goal = method == "msg_her"
    goal_dims = model.get("goal_dims") if use_goal else None
    impl = resolve_impl(model.get("ensemble_impl", "auto"), device)
    # absent keys (records made before they existed) rebuild the networks and the policy those records had
    init = model.get("init", "torch")
    if init not in INITS:
        raise ValueError(f"model.init must be one of {', '.join(INITS)}, got {init!r}")
    actor_net = ActorNet(obs_dim, goal_dim, act_dim, model["actor_hidden"], goal_dims=goal_dims, use_goal=use_goal,
                         device=device, min_scale=model.get("min_scale"), hidden_init=INITS[init],
                         head_init=INITS[init])
    qvalue = EnsembleQ(model["num_critics"], obs_dim, act_dim, goal_dim, model["critic_hidden"], goal_dims=goal_dims,
                       use_goal=use_goal, impl=impl, device=device, init=INITS[init])
    loss = MSGLoss(actor_net, qvalue, gamma=loss_cfg["gamma"], cql_alpha=loss_cfg["cql_alpha"], beta=loss_cfg["beta"],
                   td_weight=loss_cfg["td_weight"], bc_steps=loss_cfg["bc_steps"],
                   target_entropy=loss_cfg.get("target_entropy"), init_alpha=loss_cfg["init_alpha"],
                   reward=loss_cfg["reward"], terminate_at_goal=loss_cfg["terminate_at_goal"],
                   autocast=model.get("autocast"), act_dim=act_dim).to(device)
    optimizers = [
        torch.optim.Adam([p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad], lr=optim["critic_lr"]),
        torch.optim.Adam(loss.actor_net.parameters(), lr=optim["actor_lr"]),
        torch.optim.Adam([loss.log_alpha], lr=optim["alpha_lr"]),
    ]
    updater = SoftUpdate(loss, tau=loss_cfg["tau"])
    policy = make_actor(actor_net, eval_action=model.get("eval_action", "mode"), seed=int(cfg.get("seed", 0)))
    return Agent(loss_module=loss, optimizers=optimizers, policy=policy, target_updaters=[updater],
                 on_step=loss.on_step)
