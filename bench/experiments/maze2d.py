"""The Maze2D experiment: one method of the seed's QRL table trained offline on a PointMaze dataset, scored in MuJoCo.

:func:`resolve` gives one run's config (the method's profile over :func:`base_config`, then dotted overrides);
:func:`run` is the one run skeleton (bench/core/run.py) around this table's body: train in the one loop
(bench/core/loop.py) on the goal-conditioned sampler (or the method's own), evaluate under every protocol, keep the
weights and draw the rollouts; :func:`prepare` builds the datasets once, before the jobs. A planner (the registry's
kind ``planner``) and a method that acts with another run's model (``acts_with``) train nothing: they are evaluated
at once.

Differences from the paper's setting (``DIFFERENCES``, the rows the report shows):

[differences]
"""
from __future__ import annotations

import copy
import importlib.util
import shutil
import sys
from pathlib import Path
from typing import Iterable

import torch

from algos import registry
from bench.core import artifacts, deviations as deviations_data, loop
from bench.core.config import (CEILINGS, PRECISION, ConfigError, apply_override, check_choices, check_common,
                               check_names, check_profile, check_ranges, deep_merge)
from bench.core.records import SCHEMA_VERSION, check_writable, config_hash, read_record
from bench.core.run import Run, execute
from bench.tasks.maze2d import critic_probe, datasets, evaluate, pictures
from bench.tasks.maze2d.datasets import PROFILE_SIZES
from bench.tasks.maze2d.mazes import MAZES, Maze, get_maze
from bench.tasks.maze2d.replay import GoalConditionedSampler

SUITE = "qrl_maze2d"
DIFFERENCES = deviations_data.rows(
    ("Data: regenerated here with the D4RL maze2d recipe (Q-iteration planner over cells, PD waypoint controller, "
     "N(0, 0.5) action noise, one stream with a new goal on each reach, episodes split at goal changes) in "
     "gymnasium-robotics PointMaze (MuJoCo), written as Minari datasets: 1M / 2M / 4M transitions (paper), 1M each "
     "(quick)",
     "D4RL's published maze2d-umaze / medium / large-v1 datasets (mujoco-py)",
     "No dataset can be downloaded here; the recipe is D4RL's generation script, the simulator today's MuJoCo."),
    ("Success radius 0.45 (PointMaze's own test); scores normalised with D4RL's published min / max returns (and, "
     "beside them, with locally measured random / expert returns)",
     "D4RL's radius 0.5 and its reference returns",
     "The environment's success test; D4RL's references keep the cells comparable with the seed's numbers."),
    ("Evaluation: 500 episodes per protocol and run (quick, paper), 3 training seeds; our ± is the std over training "
     "seeds; quick trains fewer steps than the paper (each method's Deviations say how many)",
     "the seed's numbers and ± come from its papers' tables",
     "The CPU budget; the two ± may measure different spreads."),
)
__doc__ = deviations_data.docstring(__doc__, {"setting": DIFFERENCES}, marker="[differences]")


# ------------------------------------------------------------------------------------------------ config
# Shared defaults per profile; an algorithm's profile is merged over these.
_EVAL_EPISODES = {"paper": 500, "quick": 500, "smoke": 10}
_CURVE_EPISODES = {"paper": 100, "quick": 50, "smoke": 5}


def base_config(profile: str) -> dict:
    """The task's shared defaults; a method's profile is merged over them."""
    return {
        "schema": SCHEMA_VERSION,
        "device": "cpu",
        "threads": 1,
        "precision": dict(PRECISION),
        "dataset": {"size": None, "seed": 0, "root": None},
        "train": {"steps": 1000, "batch_size": 256, "eval_every": 0, "log_every": 100, "checkpoint_every": 0},
        "sampler": {"goals": {}, "success_radius": 0.45},
        "eval": {"protocols": None, "episodes": _EVAL_EPISODES[profile],  # None: every protocol the maze has
                 "curve_episodes": _CURVE_EPISODES[profile], "seed": 10_000},
        "logger": {"backend": "csv"},
    }


def resolve(method: str, column: str, profile: str, seed: int = 0, overrides: Iterable[str] = ()) -> dict:
    """The full config of one run (the method's profile over the shared base, then the overrides); ``column`` is
    the maze."""
    spec = registry.get(method, SUITE)
    profiles = spec.profile_table()
    get_maze(column)
    check_profile(profile)
    if profile not in profiles:
        raise ValueError(f"method {method!r} has no profile {profile!r}; valid: {', '.join(profiles)}")
    cfg = deep_merge(base_config(profile), profiles[profile])
    cfg.update({"suite": SUITE, "method": method, "column": column, "profile": profile, "seed": int(seed)})
    if spec.acts_with:
        cfg["acts_with"] = spec.acts_with
    if spec.needs:  # filled by the runner: the config hash of each run this one needs, and where its record lies
        cfg["needs"] = {dep: None for dep in spec.needs}
        cfg["inputs"] = {dep: None for dep in spec.needs}
    cfg["dataset"]["size"] = cfg["dataset"]["size"] or PROFILE_SIZES[profile][column]
    for assignment in overrides:
        apply_override(cfg, assignment, spec.optional_keys)
    if cfg["column"] not in MAZES:
        raise ValueError(f"column={cfg['column']!r}: unknown maze; valid: {', '.join(MAZES)}")
    if cfg["eval"]["protocols"] is None:
        has_tasks = bool(MAZES[cfg["column"]].ogbench_tasks)
        cfg["eval"]["protocols"] = ["single_goal", "multi_goal"] + (["ogbench_tasks"] if has_tasks else [])
    validate(cfg)
    return cfg


# what a run's values must satisfy beyond their types (checked before any work starts)
RANGES = {"seed": (0, None), "threads": (1, None), "dataset.size": (1, None), "dataset.seed": (0, None),
          "train.steps": (0, None), "train.batch_size": (1, None), "train.log_every": (1, None),
          "train.eval_every": (0, None), "train.checkpoint_every": (0, None), "eval.episodes": (1, None),
          "eval.curve_episodes": (1, None), "eval.seed": (0, None), "sampler.success_radius": (0.0, None)}


def validate(cfg: dict) -> None:
    """Ranges, protocols, device and logger of a resolved config: one ConfigError line naming the key."""
    spec = registry.get(cfg["method"], SUITE)
    check_ranges(cfg, {**RANGES, **spec.ranges})
    check_common(cfg)
    check_choices(cfg, spec.choices)
    check_protocols("eval.protocols", cfg["eval"]["protocols"], cfg["column"])
    device = str(cfg["device"])
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={device}: this torch build sees no CUDA device; valid here: cpu")
    if not (device == "cpu" or device.startswith("cuda") or device == "mps"):
        raise ConfigError(f"device={device}: valid: cpu, cuda, cuda:<index>")
    if cfg["logger"]["backend"] not in loop.LOGGERS:
        raise ConfigError(f"logger.backend={cfg['logger']['backend']}: valid: {', '.join(loop.LOGGERS)}")
    if cfg["logger"]["backend"] in LOGGER_PACKAGES and importlib.util.find_spec(cfg["logger"]["backend"]) is None:
        here = [b for b in loop.LOGGERS if b not in LOGGER_PACKAGES or importlib.util.find_spec(b) is not None]
        raise ConfigError(f"logger.backend={cfg['logger']['backend']}: the {cfg['logger']['backend']} package is not "
                          f"installed; valid here: {', '.join(here)}")


LOGGER_PACKAGES = ("tensorboard", "wandb")  # logger backends that need a package of their name


def check_protocols(label: str, protocols: list, column: str) -> None:
    """``protocols`` are protocols of maze ``column`` (ogbench_tasks only where the maze has them)."""
    check_names(label, protocols, evaluate.PROTOCOLS, noun="protocol")
    for protocol in protocols:
        if protocol == "ogbench_tasks" and not MAZES[column].ogbench_tasks:
            raise ConfigError(f"{label}: maze {column!r} has no ogbench_tasks (only medium and large do)")


def finished_record(record_path: str | Path, command: str) -> dict:
    """The record at ``record_path`` when it is a finished Maze2D run's (what ``bench <command>`` reads); else one
    ConfigError line, before anything is loaded."""
    record = read_record(record_path)
    if record is None or record.get("status") != "ok" or not isinstance(record.get("config"), dict):
        raise ConfigError(f"--record {record_path}: not a finished run's record")
    if record.get("suite", SUITE) != SUITE:
        raise ConfigError(f"--record {record_path}: a {record['suite']} record; bench {command} takes Maze2D "
                          f"({SUITE}) records")
    return record


def check_episodes(label: str, episodes: int | None) -> None:
    if episodes is not None and not 1 <= episodes <= CEILINGS["episodes"]:
        raise ConfigError(f"{label} {episodes}: must be in [1, {CEILINGS['episodes']}]")


def resolve_goal_specs(cfg: dict, maze: Maze) -> dict[str, dict]:
    """``{"kind": "eval_goal"}`` becomes the maze's fixed single-goal xy."""
    goals = {}
    for name, spec in cfg["sampler"]["goals"].items():
        if spec.get("kind") == "eval_goal":
            spec = {"kind": "fixed", "xy": maze.cell_to_xy(maze.eval_goal_cell).tolist()}
        goals[name] = spec
    return goals


def evaluate_all(policy, cfg: dict, maze: Maze, episodes: int, local_ref: dict, device) -> dict:
    policy.eval()
    metrics = {}
    for protocol in cfg["eval"]["protocols"]:
        metrics[protocol] = evaluate.evaluate(policy, maze, protocol, episodes, seed=cfg["eval"]["seed"],
                                              local_ref=local_ref, device=device)
    policy.train()
    return metrics


def _curve_point(metrics: dict) -> dict:
    point = {}
    for protocol, values in metrics.items():
        for key in ("normalized_d4rl", "success"):
            if key in values:
                point[f"eval/{protocol}/{key}"] = values[key]
    return point


# ------------------------------------------------------------------------------------------------ run
def run(cfg: dict, record_path: str | Path, quiet: bool = False) -> dict:
    """Train (or, for a method that trains nothing, build) and evaluate one configuration; write and return its
    record (bench/core/run.py: a failure inside is a returned failed record)."""
    return execute(cfg, record_path, _body, loop.device_description(cfg["device"]), quiet)


def _body(run: Run, quiet: bool) -> None:
    cfg, record = run.cfg, run.record
    spec = registry.get(cfg["method"], SUITE)
    device = torch.device(cfg["device"])
    label = f"{cfg['method']} {cfg['column']} s{cfg['seed']}"
    with run.phase("setup"):
        loop.seed_everything(cfg["seed"])
        maze = get_maze(cfg["column"])  # resolved once: everything below is handed the Maze (the record keeps its name)
        name = datasets.dataset_name(cfg["column"], int(cfg["dataset"]["size"]), int(cfg["dataset"]["seed"]))
        manifest = datasets.read_manifest(name, cfg["dataset"]["root"])
        record["data"][name] = manifest["flat_sha256"]
        local_ref = manifest["reference_scores"]["local"]
        if spec.kind == registry.PLANNER:
            policy = planner_policy(cfg, maze)
        elif spec.kind == registry.ACTS_WITH:  # another run's trained model, acted with in this method's way
            policy = acting_agent(cfg, device).policy
        else:
            data = datasets.load(name, device=device, root=cfg["dataset"]["root"])
            dims = (data["observation"].shape[-1], data["observation"].shape[-1], data["action"].shape[-1])
            agent = spec.hook("make_agent")(cfg, *dims, device)
            attach_needed(agent, cfg)
            sampler = make_sampler(cfg, agent, data, maze, device)
            del data
            policy = agent.policy
    if spec.kind == registry.TRAINED:
        train = cfg["train"]
        work_dir = run.sibling(".work")
        checkpoint = loop.Checkpoint(work_dir / "checkpoint.pt", int(train.get("checkpoint_every", 0)),
                                     record["config_hash"], generators=[sampler.generator])
        if not checkpoint.path.exists() and (work_dir / "logs").exists():
            shutil.rmtree(work_dir / "logs")  # a fresh run: logs of an earlier (other-config) run must not be appended to
        logger = loop.make_logger(cfg["logger"]["backend"], label.replace(" ", "-"), work_dir / "logs", cfg)
        with run.phase("train"):  # includes its sub-phases sample_s and curve_eval_s
            record["curve"], record["resumed_from_step"] = loop.train(
                agent, run.timed("sample", sampler.sample), int(train["steps"]), label=label,
                log_every=int(train["log_every"]), eval_every=int(train["eval_every"]), checkpoint=checkpoint,
                evaluate=run.timed("curve_eval", lambda step: _curve_point(evaluate_all(
                    policy, cfg, maze, cfg["eval"]["curve_episodes"], local_ref, device))),
                logger=logger, quiet=quiet)
        record["train_steps_done"] = int(train["steps"])
    else:
        record["train_steps_done"] = 0
    if not quiet:
        print(f"{label}: evaluating ({', '.join(cfg['eval']['protocols'])}; {cfg['eval']['episodes']} episodes "
              "each)", file=sys.stderr)
    with run.phase("eval"):
        record["metrics"] = evaluate_all(policy, cfg, maze, int(cfg["eval"]["episodes"]), local_ref, device)
    if spec.kind == registry.TRAINED:
        record["curve"].append({"step": int(cfg["train"]["steps"]), **_curve_point(record["metrics"])})
        with run.phase("weights"):  # the weights first: the record that names their checksum is the manifest
            record["weights"] = save_weights(agent, cfg, dims, run.record_path)
    with run.phase("pictures"):
        picture = rollouts_picture(policy, cfg, maze, run.sibling(".rollouts.png"))
        record["pictures"] = {"rollouts": picture.name}
    if spec.kind == registry.TRAINED:
        checkpoint.remove()


def make_sampler(cfg: dict, agent, data, maze: Maze, device):
    """The batches ``agent`` trains on: goal-conditioned transitions, or the method's own (its ``make_sampler`` hook:
    Diffuser's trajectory windows)."""
    spec = registry.get(cfg["method"], SUITE)
    if "make_sampler" in spec.hooks:
        return spec.hook("make_sampler")(cfg, agent, data, maze, device)
    return GoalConditionedSampler(data, resolve_goal_specs(cfg, maze), cfg["train"]["batch_size"], seed=cfg["seed"],
                                  success_radius=cfg["sampler"]["success_radius"], device=device)


# ------------------------------------------------------------------------------------------------ planners
def planner_policy(cfg: dict, maze: Maze, needed: dict | None = None):
    """A planner method (the registry's kind ``planner``: MPPI) as a policy: its model and cost built here from the
    task (``planner.model`` = ``simulator``: the ground-truth MuJoCo dynamics; ``planner.cost`` by name; or ``qrl``:
    the needed QRL run's latent model and quasimetric, through the method's ``QRLValue`` hook), the planner itself
    from its ``make_planner`` hook. ``needed``: agents already in hand by name (else each is loaded from its run's
    record, :func:`needed_agent`)."""
    from tensordict.nn import TensorDictModule

    from bench.tasks.maze2d import simulator

    spec = registry.get(cfg["method"], SUITE)
    p = cfg["planner"]
    generator = torch.Generator().manual_seed(int(cfg["seed"]))
    if p["model"] == "simulator":
        sim = simulator.PointMazeSimulator(maze)
        model, cost = sim.model_fn, simulator.make_cost(p["cost"], maze)
    elif p["model"] == "qrl":
        if p["cost"] != "qrl":
            raise ConfigError(f"planner.cost={p['cost']}: a QRL-model planner plans with its quasimetric; valid: qrl")
        qrl = (needed or {}).get("qrl") or needed_agent(cfg, "qrl")
        value = spec.hook("QRLValue")(qrl.loss_module)
        model, cost = value.model, value.cost
    else:
        raise ConfigError(f"planner.model={p['model']}: valid: simulator, qrl")
    planner = spec.hook("make_planner")(cfg, model, cost, generator)
    return TensorDictModule(simulator.PlannerPolicy(planner), in_keys=["observation", "goal"], out_keys=["action"])


def acting_agent(cfg: dict, device="cpu", needed: dict | None = None):
    """The agent of a method that acts with another run's trained model (the registry's ``acts_with``: Diffuser's
    controller and QRL-guided variants act with the ``diffuser`` run's U-Net): this method's agent (its own
    ``planner`` section) with that run's kept weights loaded, then what else it needs attached (the QRL guide). The
    model sections must be the other run's; a difference is refused, naming the key. ``needed``: agents already in
    hand by name, with ``(agent, config, dims)`` for the one acted with (else each is loaded from its run's record)."""
    spec = registry.get(cfg["method"], SUITE)
    base_name, given = spec.acts_with, dict(needed or {})
    if base_name in given:
        base, base_config, dims = given[base_name]
    else:
        base, base_record = needed_agent(cfg, base_name), read_record(cfg["inputs"][base_name])
        base_config, dims = base_record["config"], base_record["weights"]["dims"]
    for section in ("model", "loss"):
        if base_config.get(section) != cfg.get(section):
            raise ConfigError(f"{section}: {cfg['method']} acts with the {base_name} run's model, whose {section} "
                              f"section is {base_config.get(section)}, not {cfg.get(section)}")
    agent = spec.hook("make_agent")(cfg, *dims, torch.device(device))
    agent.loss_module.load_state_dict(base.loss_module.state_dict())
    if "attach" in spec.hooks:
        others = {dep: (base if dep == base_name else given.get(dep) or needed_agent(cfg, dep)) for dep in spec.needs}
        spec.hook("attach")(agent, cfg, others)
    return agent


def needed_agent(cfg: dict, dependency: str):
    """The trained agent of the run ``cfg`` depends on (``inputs.<dependency>``: its record), verified: its weights'
    checksum, and its config against the hash the runner planned with (``needs.<dependency>``)."""
    path = (cfg.get("inputs") or {}).get(dependency)
    if not path:
        raise ConfigError(f"inputs.{dependency}: {cfg['method']} needs a finished {dependency} run of the same maze and "
                          f"seed; run it in a sweep (the suite declares the dependency) or --set "
                          f"inputs.{dependency}=<its record>")
    agent, record = load_agent(path)
    wanted = (cfg.get("needs") or {}).get(dependency)
    found = config_hash(record["config"])
    if wanted is not None and found != wanted:
        raise artifacts.ArtifactError(
            f"{dependency} run {path} has config {found[:12]}…, but this run was planned on {wanted[:12]}…; "
            f"produce it with: {_rerun_command(record, Path(path))}")
    return agent


# ------------------------------------------------------------------------------------------------ kept weights
def weights_path(record_path: str | Path) -> Path:
    """Where a run's final weights live: beside its record (git-ignored; regenerable)."""
    record_path = Path(record_path)
    return record_path.with_name(record_path.stem + ".weights.pt")


def save_weights(agent, cfg: dict, dims: tuple[int, int, int], record_path: str | Path) -> dict:
    """The final weights of every network of the run (policy, critics, dynamics: the loss module's state) as a
    verified artefact (rescued elsewhere on a full disk: ``artifacts.save_kept_weights``); returns the record's
    ``"weights"`` entry (file name, sha256, dims)."""
    state = {"loss_module": agent.loss_module.state_dict(), "dims": list(dims), "method": cfg["method"],
             "config_hash": config_hash(cfg)}
    return {**artifacts.save_kept_weights(weights_path(record_path), state, cfg), "dims": list(dims)}


PICTURE_EPISODES = 4  # episodes drawn per protocol


def rollouts_picture(policy, cfg: dict, maze: Maze, out: str | Path, episodes: int = PICTURE_EPISODES) -> Path:
    """The first ``episodes`` evaluation episodes of every protocol of ``cfg`` (the same tasks and seeds as the
    record's), drawn over the maze as one PNG; a method that ``draws_plans`` (Diffuser) adds its plans."""
    spec = registry.get(cfg["method"], SUITE)
    policy.eval()
    panels = []
    for protocol in cfg["eval"]["protocols"]:
        result = evaluate.paths(policy, maze, protocol, episodes, seed=cfg["eval"]["seed"], device=cfg["device"])
        plans = policy.module.last_plans() if spec.draws_plans else None
        if plans is not None:  # a trajectory planner's plans, drawn beside the paths
            result["plans"] = plans.numpy()
        panels.append((protocol.replace("_", "-"), result))
    policy.train()
    title = f"{cfg['method']} on {cfg['column']} ({cfg['profile']}, seed {cfg['seed']})"
    return pictures.draw_paths(maze, panels, out, title=title)


def draw_rollouts(record_path: str | Path, out: str | Path | None = None,
                  episodes: int = PICTURE_EPISODES) -> Path:
    """``bench rollouts``: the picture of a finished run's kept policy (default: beside its record)."""
    record_path = Path(record_path)
    finished_record(record_path, "rollouts")
    check_episodes("--episodes", episodes)
    out = Path(out) if out else record_path.with_name(record_path.stem + ".rollouts.png")
    if out.is_dir() or out.suffix != ".png":
        raise ConfigError(f"--out {out}: a picture is a .png file, not {'a folder' if out.is_dir() else out.name}")
    try:  # before the weights are loaded and the episodes run
        check_writable(out.parent, what=f"--out {out}: folder")
    except OSError as error:
        raise ConfigError(str(error)) from None
    agent, record = load_agent(record_path)
    return rollouts_picture(agent.policy, record["config"], get_maze(record["config"]["column"]), out, episodes)


def _rerun_command(record: dict, record_path: Path) -> str:
    command = (record.get("runner") or {}).get("command")
    if command:
        return f"{command} --retry-failed  (after moving {record_path.name} aside)"
    return (f"python -m bench train --suite {record['suite']} --method {record['method']} --column {record['column']} "
            f"--profile {record['profile']} --seed {record['seed']} --out {record_path}")


def evaluation_overrides(record: dict, assignments: Iterable[str]) -> dict:
    """The record's config with evaluation-time ``--set`` values applied: only the method's ``evaluation_keys`` in the
    registry (how a kept policy acts, never what was trained, e.g. MSG's ``model.eval_action``; protocols, episodes
    and seed have their own flags). Any other key is refused in one line."""
    cfg = copy.deepcopy(record["config"])
    allowed = registry.get(cfg["method"], SUITE).evaluation_keys
    for assignment in assignments:
        key = assignment.split("=", 1)[0].strip()
        if key not in allowed:
            raise ValueError(f"--set {key}: not an evaluation-time key of {record['method']} (the kept weights were "
                             f"trained with the record's value); valid: {', '.join(allowed) or 'none for this method'}")
        apply_override(cfg, assignment)
    check_choices(cfg, registry.get(cfg["method"], SUITE).choices)
    return cfg


def load_agent(record_path: str | Path, device: str | torch.device = "cpu", overrides: Iterable[str] = ()):
    """``(agent, record)``: the agent of a finished run rebuilt from its record's config and its kept weights,
    refused (ArtifactError naming the run that produces them) when missing, damaged or of another config.
    ``overrides``: evaluation-time ``key=value`` settings (:func:`evaluation_overrides`) for the rebuilt agent."""
    record_path = Path(record_path)
    record = read_record(record_path)
    if record is None or record.get("status") != "ok":
        raise artifacts.ArtifactError(f"{record_path} is not a finished run's record")
    acting_cfg = evaluation_overrides(record, overrides)
    spec = registry.get(record["method"], SUITE)
    if spec.kind == registry.ACTS_WITH:  # its model is another run's: rebuilt from that run's kept weights
        return acting_agent(acting_cfg, device), record
    run_name = f"{record['method']}/{record['column']}/{record['profile']}-seed{record['seed']}"
    kept = record.get("weights")
    if not kept:
        raise artifacts.ArtifactError(f"run {run_name} kept no weights (its record predates kept weights); "
                                      f"produce them with: {_rerun_command(record, record_path)}")
    state = artifacts.load_torch(artifacts.kept_weights_path(record_path, kept), kept["sha256"],
                                 f"weights of run {run_name}", _rerun_command(record, record_path))
    if state["config_hash"] != kept.get("saved_under_hash", config_hash(record["config"])):  # bench.core.migrate
        raise artifacts.ArtifactError(f"weights of run {run_name} were trained with another config "
                                      f"({state['config_hash'][:12]}…, record {config_hash(record['config'])[:12]}…); "
                                      f"produce them with: {_rerun_command(record, record_path)}")
    agent = spec.hook("make_agent")(acting_cfg, *state["dims"], torch.device(device))
    agent.loss_module.load_state_dict(state["loss_module"])
    attach_needed(agent, record["config"])
    return agent, record


def attach_needed(agent, cfg: dict) -> None:
    """Hand a trained method what it takes from the runs it needs (the registry's ``needs``), through its ``attach``
    hook (``attach(agent, cfg, {method: agent})``); a method without the hook needs nothing at training time."""
    spec = registry.get(cfg["method"], SUITE)
    if "attach" in spec.hooks:
        spec.hook("attach")(agent, cfg, {dep: needed_agent(cfg, dep) for dep in spec.needs})


def rescore(record_path: str | Path, protocols: list[str] | None = None, episodes: int | None = None,
            seed: int | None = None, device: str = "cpu", overrides: Iterable[str] = ()) -> dict:
    """Re-evaluate a finished run's kept policy without retraining (``bench eval``): by default the record's own
    protocols, episode count and evaluation seed, which reproduces its metrics exactly; ``overrides``: evaluation-time
    ``key=value`` settings (e.g. ``model.eval_action=mode`` for MSG)."""
    cfg = evaluation_overrides(finished_record(record_path, "eval"), overrides)  # every check before any load
    if protocols:
        check_protocols("--protocol", list(protocols), cfg["column"])
    check_episodes("--episodes", episodes)
    if seed is not None and seed < 0:
        raise ConfigError(f"--eval-seed {seed}: must be ≥ 0")
    agent, record = load_agent(record_path, device, overrides)
    torch.set_num_threads(int(cfg["threads"]))
    cfg["eval"]["protocols"] = list(protocols or cfg["eval"]["protocols"])
    cfg["eval"]["seed"] = int(cfg["eval"]["seed"] if seed is None else seed)
    name = datasets.dataset_name(cfg["column"], int(cfg["dataset"]["size"]), int(cfg["dataset"]["seed"]))
    local_ref = datasets.read_manifest(name, cfg["dataset"]["root"])["reference_scores"]["local"]
    return evaluate_all(agent.policy, cfg, get_maze(cfg["column"]), int(episodes or cfg["eval"]["episodes"]), local_ref,
                        torch.device(device))


PROBED_METHODS = ("qrl",)  # methods whose loss module has ``distance(s, g)``, the learned state-to-goal distance


def probe_distance(record_paths: Iterable[str | Path]) -> list[dict]:
    """``bench probe``: :func:`critic_probe.probe` of each finished run's kept critic (``loss_module.distance``);
    every record is checked before the first is probed."""
    record_paths = list(record_paths)
    for path in record_paths:
        record = finished_record(path, "probe")
        if record.get("method") not in PROBED_METHODS:
            raise ConfigError(f"--record {path}: method {record.get('method')!r} has no learned state-to-goal "
                              f"distance; valid: a record of {', '.join(PROBED_METHODS)}")
    probes = []
    for path in record_paths:
        agent, record = load_agent(path)
        agent.loss_module.eval()
        probes.append({"record": str(path), **critic_probe.probe(agent.loss_module.distance, get_maze(record["column"]))})
    return probes


# ------------------------------------------------------------------------------------------------ backend
def prepare(cfgs: list[dict], console) -> None:
    """Build every dataset the runs of ``cfgs`` need, once, here in the parent (jobs running side by side must not
    race to build the same dataset)."""
    needed = {}
    for cfg in cfgs:
        d = cfg["dataset"]
        needed[(cfg["column"], int(d["size"]), int(d["seed"]), d["root"])] = None
    for maze, size, seed, root in needed:
        console.print(f"dataset {datasets.dataset_name(maze, size, seed)}: checking / building")
        datasets.ensure(maze, size, seed, root=root, quiet=True)
