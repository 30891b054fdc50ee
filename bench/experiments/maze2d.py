"""The Maze2D experiment: one method of ``algos`` trained offline on a PointMaze dataset, scored in MuJoCo.

The default backend of the runner (a suite without ``"backend"``): :func:`resolve` gives one run's config (the
method's profile over :func:`base_config`, then dotted overrides), :func:`run` trains it in the one loop
(bench/core/loop.py) on the goal-conditioned sampler and evaluates it under every protocol → an atomic result
record; :func:`implemented` and :func:`prepare` (build the datasets once, before the jobs) complete the backend.
A NaN/inf loss marks the run failed with its step; nothing already written is overwritten by a failure.
"""
from __future__ import annotations

import copy
import shutil
import sys
import time
from pathlib import Path
from typing import Iterable

import torch

import algos
from bench.core import artifacts, deviations as deviations_data, loop
from bench.core.config import (ConfigError, apply_override, check_common, check_names, check_profile, check_ranges,
                               deep_merge)
from bench.core.records import SCHEMA_VERSION, config_hash, package_versions, read_record, write_record
from bench.tasks.maze2d import critic_probe, datasets, evaluate, pictures
from bench.tasks.maze2d.datasets import PROFILE_SIZES
from bench.tasks.maze2d.mazes import MAZES, Maze, get_maze
from bench.tasks.maze2d.replay import GoalConditionedSampler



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
        "dataset": {"size": None, "seed": 0, "root": None},
        "train": {"steps": 1000, "batch_size": 256, "eval_every": 0, "log_every": 100, "checkpoint_every": 0},
        "sampler": {"goals": {}, "success_radius": 0.45},
        "eval": {"protocols": None, "episodes": _EVAL_EPISODES[profile],  # None: every protocol the maze has
                 "curve_episodes": _CURVE_EPISODES[profile], "seed": 10_000},
        "logger": {"backend": "csv"},
    }




def optional_keys(algo: str | None) -> dict:
    """An algorithm module's ``OPTIONAL_CONFIG``: dotted keys that may be set from the command line although no
    profile lists them (their documented off value is what the module uses when they are absent)."""
    if not algo:
        return {}
    module, _ = algos.get(algo)
    return getattr(module, "OPTIONAL_CONFIG", {})




def resolve(algo: str, maze: str, profile: str, seed: int = 0, overrides: Iterable[str] = ()) -> dict:
    """The full config of one run (algorithm profile over the shared base, then the overrides)."""
    _, profiles = algos.get(algo)
    get_maze(maze)
    check_profile(profile)
    if profile not in profiles:
        raise ValueError(f"algorithm {algo!r} has no profile {profile!r}; valid: {', '.join(profiles)}")
    cfg = deep_merge(base_config(profile), profiles[profile])
    cfg.update({"algo": algo, "maze": maze, "profile": profile, "seed": int(seed)})
    cfg["dataset"]["size"] = cfg["dataset"]["size"] or PROFILE_SIZES[profile][maze]
    for assignment in overrides:
        apply_override(cfg, assignment, optional_keys(algo))
    if cfg["maze"] not in MAZES:
        raise ValueError(f"unknown maze {cfg['maze']!r}; valid: {', '.join(MAZES)}")
    if cfg["eval"]["protocols"] is None:
        has_tasks = bool(MAZES[cfg["maze"]].ogbench_tasks)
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
    check_ranges(cfg, RANGES)
    module, _ = algos.get(cfg["algo"])
    check_ranges(cfg, getattr(module, "CONFIG_RANGES", {}))
    check_common(cfg)
    check_names("eval.protocols", cfg["eval"]["protocols"], evaluate.PROTOCOLS, noun="protocol")
    for protocol in cfg["eval"]["protocols"]:
        if protocol == "ogbench_tasks" and not MAZES[cfg["maze"]].ogbench_tasks:
            raise ConfigError(f"eval.protocols: maze {cfg['maze']!r} has no ogbench_tasks (only medium and large do)")
    device = str(cfg["device"])
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={device}: this torch build sees no CUDA device; valid here: cpu")
    if not (device == "cpu" or device.startswith("cuda") or device == "mps"):
        raise ConfigError(f"device={device}: valid: cpu, cuda, cuda:<index>")
    if cfg["logger"]["backend"] not in loop.LOGGERS:
        raise ConfigError(f"logger.backend={cfg['logger']['backend']}: valid: {', '.join(loop.LOGGERS)}")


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
def new_record(cfg: dict, name: str, manifest: dict) -> dict:
    """A run's record before it has results (docs/interfaces.md), trained or planned alike."""
    return {"schema": SCHEMA_VERSION, "status": "running", "algo": cfg["algo"], "maze": cfg["maze"],
            "profile": cfg["profile"], "seed": cfg["seed"], "config": cfg, "config_hash": config_hash(cfg),
            "dataset": {"name": name, "flat_sha256": manifest["flat_sha256"]}, "metrics": {}, "curve": [],
            "failure": None, "versions": package_versions(), "device": loop.device_description(cfg["device"]),
            "threads": int(cfg["threads"]), "resumed_from_step": 0}


def run(cfg: dict, record_path: str | Path, quiet: bool = False) -> dict:
    """Train and evaluate one configuration; write and return its result record."""
    record_path = Path(record_path)
    work_dir = record_path.with_name(record_path.stem + ".work")
    cfg_hash = config_hash(cfg)
    device = torch.device(cfg["device"])
    torch.set_num_threads(int(cfg["threads"]))
    loop.seed_everything(cfg["seed"])
    started = time.perf_counter()
    maze = get_maze(cfg["maze"])  # resolved once: everything below is handed the Maze (the record keeps its name)

    name = datasets.dataset_name(cfg["maze"], int(cfg["dataset"]["size"]), int(cfg["dataset"]["seed"]))
    data = datasets.load(name, device=device, root=cfg["dataset"]["root"])
    manifest = datasets.read_manifest(name, cfg["dataset"]["root"])
    local_ref = manifest["reference_scores"]["local"]

    module, _ = algos.get(cfg["algo"])
    if getattr(module, "PLANNER", False):
        del data
        return run_planner(cfg, planner_policy(cfg, module, maze), maze, record_path, name, manifest, started, quiet)
    if cfg.get("acts_with"):  # another run's trained model, acted with in this method's way: nothing to train
        del data
        return run_planner(cfg, acting_agent(cfg, module, device).policy, maze, record_path, name, manifest, started,
                           quiet)
    obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
    agent = module.make_agent(cfg, obs_dim, obs_dim, act_dim, device)
    attach_needed(agent, cfg, module)
    train = cfg["train"]
    sampler = make_sampler(cfg, module, agent, data, maze, device)
    del data

    checkpoint = loop.Checkpoint(work_dir / "checkpoint.pt", int(train.get("checkpoint_every", 0)), cfg_hash,
                                 generators=[sampler.generator])
    if not checkpoint.path.exists() and (work_dir / "logs").exists():
        shutil.rmtree(work_dir / "logs")  # a fresh run: logs of an earlier (other-config) run must not be appended to
    label = f"{cfg['algo']}-{cfg['maze']}-{cfg['profile']}-seed{cfg['seed']}"
    logger = loop.make_logger(cfg["logger"]["backend"], label, work_dir / "logs", cfg)

    record = new_record(cfg, name, manifest)
    steps = int(train["steps"])
    timing = PhaseTimes(setup_s=time.perf_counter() - started)
    try:
        curve, record["resumed_from_step"] = loop.train(
            agent, timing.timed("sample_s", sampler.sample), steps, label=f"{cfg['algo']} {cfg['maze']} s{cfg['seed']}",
            log_every=int(train["log_every"]), eval_every=int(train["eval_every"]), checkpoint=checkpoint,
            evaluate=timing.timed("curve_eval_s", lambda step: _curve_point(evaluate_all(
                agent.policy, cfg, maze, cfg["eval"]["curve_episodes"], local_ref, device))),
            logger=logger, quiet=quiet)
        timing.close_training()
        record["curve"] = curve
        if not quiet:
            print(f"{label}: evaluating ({', '.join(cfg['eval']['protocols'])}; {cfg['eval']['episodes']} episodes "
                  "each)", file=sys.stderr)
        record["metrics"] = timing.timed("final_eval_s", evaluate_all)(agent.policy, cfg, maze,
                                                                        cfg["eval"]["episodes"], local_ref, device)
        record["curve"].append({"step": steps, **_curve_point(record["metrics"])})
        record["status"] = "ok"
        record["train_steps_done"] = steps
    except loop.NonFiniteLoss as error:
        timing.close_training()
        record["status"] = "failed"
        record["failure"] = loop.failure(error)
        record["train_steps_done"] = error.step
    # On Ctrl-C nothing new is saved: an interrupt can land mid-update; the last periodic checkpoint is consistent.
    if record["status"] == "ok":  # the weights first: the record that names their checksum is the manifest
        record["weights"] = save_weights(agent, cfg, (obs_dim, obs_dim, act_dim), record_path)
        picture = timing.timed("pictures_s", rollouts_picture)(
            agent.policy, cfg, maze, record_path.with_name(record_path.stem + ".rollouts.png"))
        record["pictures"] = {"rollouts": picture.name}
    record["wall_time_s"] = time.perf_counter() - started
    record["timing"] = timing.as_dict()
    write_record(record_path, record)
    if record["status"] == "ok":
        checkpoint.remove()
    return record


def make_sampler(cfg: dict, module, agent, data, maze: Maze, device):
    """The batches ``agent`` trains on: goal-conditioned transitions, or the method's own (``make_sampler``)."""
    if hasattr(module, "make_sampler"):  # a method that learns from something else than goal-conditioned transitions
        return module.make_sampler(cfg, agent, data, maze, device)
    return GoalConditionedSampler(data, resolve_goal_specs(cfg, maze), cfg["train"]["batch_size"], seed=cfg["seed"],
                                  success_radius=cfg["sampler"]["success_radius"], device=device)


class PhaseTimes:
    """Where a run's wall time goes, kept in its record as ``timing`` (seconds of this sitting: a resumed run counts
    from its restart): ``setup_s`` (data, agent, sampler), ``sample_s`` (drawing batches), ``update_s`` (the rest of
    the training loop: updates, logging, checkpoints), ``curve_eval_s`` (the learning curve's evaluations),
    ``final_eval_s`` (the record's evaluation) and ``pictures_s``. Host wall time: on CUDA an asynchronous kernel is
    counted in whichever phase waits for it."""

    def __init__(self, setup_s: float):
        self.times = {"setup_s": setup_s, "sample_s": 0.0, "update_s": 0.0, "curve_eval_s": 0.0}
        self.training_started = time.perf_counter()

    def timed(self, phase: str, fn):
        def call(*args, **kwargs):
            started = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.times[phase] = self.times.get(phase, 0.0) + time.perf_counter() - started
        return call

    def close_training(self) -> None:
        loop_s = time.perf_counter() - self.training_started
        self.times["update_s"] = loop_s - self.times["sample_s"] - self.times["curve_eval_s"]

    def as_dict(self) -> dict:
        return {k: round(v, 2) for k, v in self.times.items()}


# ------------------------------------------------------------------------------------------------ planners
def planner_policy(cfg: dict, module, maze: Maze, needed: dict | None = None):
    """A planner method (``PLANNER = True`` in its module) as a policy: its model and cost built here from the
    task (``planner.model`` = ``simulator``: the ground-truth MuJoCo dynamics; ``planner.cost`` by name), the
    planner itself from the method's ``make_planner``. ``needed``: agents already in hand by name (else each is
    loaded from its run's record, :func:`needed_agent`)."""
    from tensordict.nn import TensorDictModule

    from bench.tasks.maze2d import simulator

    p = cfg["planner"]
    generator = torch.Generator().manual_seed(int(cfg["seed"]))
    if p["model"] == "simulator":
        sim = simulator.PointMazeSimulator(maze)
        model, cost = sim.model_fn, simulator.make_cost(p["cost"], maze)
    elif p["model"] == "qrl":
        value = module.QRLValue(((needed or {}).get("qrl") or needed_agent(cfg, "qrl")).loss_module)
        if p["cost"] != "qrl":
            raise ConfigError(f"planner.cost={p['cost']}: a QRL-model planner plans with its quasimetric; valid: qrl")
        model, cost = value.model, value.cost
    else:
        raise ConfigError(f"planner.model={p['model']}: valid: simulator, qrl")
    planner = module.make_planner(cfg, model, cost, generator)
    return TensorDictModule(simulator.PlannerPolicy(planner), in_keys=["observation", "goal"], out_keys=["action"])


def acting_agent(cfg: dict, module, device="cpu", needed: dict | None = None):
    """The agent of a method that acts with another run's trained model (``acts_with``: Diffuser's controller and
    QRL-guided variants act with the ``diffuser`` run's U-Net): this method's agent (its own ``planner`` section)
    with that run's kept weights loaded, then what else it needs attached (the QRL guide). The model sections must
    be the other run's; a difference is refused, naming the key. ``needed``: agents already in hand by name, with
    ``(agent, config, dims)`` for the one acted with (else each is loaded from its run's record)."""
    base_name, given = cfg["acts_with"], dict(needed or {})
    if base_name in given:
        base, base_config, dims = given[base_name]
    else:
        base, base_record = needed_agent(cfg, base_name), read_record(cfg["inputs"][base_name])
        base_config, dims = base_record["config"], base_record["weights"]["dims"]
    for section in ("model", "loss"):
        if base_config.get(section) != cfg.get(section):
            raise ConfigError(f"{section}: {cfg['algo']} acts with the {base_name} run's model, whose {section} "
                              f"section is {base_config.get(section)}, not {cfg.get(section)}")
    agent = module.make_agent(cfg, *dims, torch.device(device))
    agent.loss_module.load_state_dict(base.loss_module.state_dict())
    needed = {dep: (base if dep == base_name else given.get(dep) or needed_agent(cfg, dep))
              for dep in dict.fromkeys([*(cfg.get("needs") or {}), *given])}
    if hasattr(module, "attach"):
        module.attach(agent, cfg, needed)
    return agent


def needed_agent(cfg: dict, dependency: str):
    """The trained agent of the run ``cfg`` depends on (``inputs.<dependency>``: its record), verified: its weights'
    checksum, and its config against the hash the runner planned with (``needs.<dependency>``)."""
    path = (cfg.get("inputs") or {}).get(dependency)
    if not path:
        raise ConfigError(f"inputs.{dependency}: {cfg['algo']} needs a finished {dependency} run of the same maze and "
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


def run_planner(cfg: dict, policy, maze: Maze, record_path: Path, name: str, manifest: dict, started: float,
                quiet: bool) -> dict:
    """A run with nothing to train (a planner, or a way to act with another run's model): every protocol evaluated
    with ``policy`` acting; the record and its picture (no weights of its own: the model is the simulator, or the
    other run's, which keeps them)."""
    if not quiet:
        print(f"{cfg['algo']} {cfg['maze']} s{cfg['seed']}: planning ({', '.join(cfg['eval']['protocols'])}; "
              f"{cfg['eval']['episodes']} episodes each)", file=sys.stderr)
    local_ref = manifest["reference_scores"]["local"]
    record = new_record(cfg, name, manifest)
    record.update(status="ok", train_steps_done=0)
    eval_started = time.perf_counter()
    record["metrics"] = evaluate_all(policy, cfg, maze, int(cfg["eval"]["episodes"]), local_ref, cfg["device"])
    record["eval_s"] = time.perf_counter() - eval_started
    picture = rollouts_picture(policy, cfg, maze, record_path.with_name(record_path.stem + ".rollouts.png"))
    record["pictures"] = {"rollouts": picture.name}
    record["wall_time_s"] = time.perf_counter() - started
    write_record(record_path, record)
    return record


# ------------------------------------------------------------------------------------------------ kept weights
def weights_path(record_path: str | Path) -> Path:
    """Where a run's final weights live: beside its record (git-ignored; regenerable)."""
    record_path = Path(record_path)
    return record_path.with_name(record_path.stem + ".weights.pt")


def save_weights(agent, cfg: dict, dims: tuple[int, int, int], record_path: str | Path) -> dict:
    """The final weights of every network of the run (policy, critics, dynamics: the loss module's state) as a
    verified artefact; returns the record's ``"weights"`` entry (file name, sha256)."""
    path = weights_path(record_path)
    state = {"loss_module": agent.loss_module.state_dict(), "dims": list(dims), "algo": cfg["algo"],
             "config_hash": config_hash(cfg)}
    return {"file": path.name, "sha256": artifacts.save_torch(path, state), "dims": list(dims)}


PICTURE_EPISODES = 4  # episodes drawn per protocol


def rollouts_picture(policy, cfg: dict, maze: Maze, out: str | Path, episodes: int = PICTURE_EPISODES) -> Path:
    """The first ``episodes`` evaluation episodes of every protocol of ``cfg`` (the same tasks and seeds as the
    record's), drawn over the maze as one PNG."""
    policy.eval()
    panels = []
    for protocol in cfg["eval"]["protocols"]:
        result = evaluate.paths(policy, maze, protocol, episodes, seed=cfg["eval"]["seed"], device=cfg["device"])
        plans = getattr(policy, "last_plans", lambda: None)()  # a planner's plans (Diffuser), drawn beside the paths
        if plans is not None:
            result["plans"] = plans.numpy()
        panels.append((protocol.replace("_", "-"), result))
    policy.train()
    title = f"{cfg['algo']} on {cfg['maze']} ({cfg['profile']}, seed {cfg['seed']})"
    return pictures.draw_paths(maze, panels, out, title=title)


def draw_rollouts(record_path: str | Path, out: str | Path | None = None,
                  episodes: int = PICTURE_EPISODES) -> Path:
    """``bench rollouts``: the picture of a finished run's kept policy (default: beside its record)."""
    record_path = Path(record_path)
    agent, record = load_agent(record_path)
    out = Path(out) if out else record_path.with_name(record_path.stem + ".rollouts.png")
    return rollouts_picture(agent.policy, record["config"], get_maze(record["config"]["maze"]), out, episodes)


def _rerun_command(record: dict, record_path: Path) -> str:
    command = (record.get("runner") or {}).get("command")
    if command:
        return f"{command} --retry-failed  (after moving {record_path.name} aside)"
    return (f"python -m bench train --algo {record['algo']} --maze {record['maze']} --profile {record['profile']} "
            f"--seed {record['seed']} --out {record_path}")


def evaluation_overrides(record: dict, assignments: Iterable[str]) -> dict:
    """The record's config with evaluation-time ``--set`` values applied: only keys the method lists in its
    ``EVALUATION_KEYS`` (how a kept policy acts, never what was trained, e.g. MSG's ``model.eval_action``; protocols,
    episodes and seed have their own flags). Any other key is refused in one line."""
    cfg = copy.deepcopy(record["config"])
    module, _ = algos.get(record["config"]["algo"])
    allowed = tuple(getattr(module, "EVALUATION_KEYS", ()))
    for assignment in assignments:
        key = assignment.split("=", 1)[0].strip()
        if key not in allowed:
            raise ValueError(f"--set {key}: not an evaluation-time key of {record['algo']} (the kept weights were "
                             f"trained with the record's value); valid: {', '.join(allowed) or 'none for this method'}")
        apply_override(cfg, assignment)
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
    if record["config"].get("acts_with"):  # its model is another run's: rebuilt from that run's kept weights
        module, _ = algos.get(record["config"]["algo"])
        return acting_agent(acting_cfg, module, device), record
    run_name = f"{record['algo']}/{record['maze']}/{record['profile']}-seed{record['seed']}"
    kept = record.get("weights")
    if not kept:
        raise artifacts.ArtifactError(f"run {run_name} kept no weights (its record predates kept weights); "
                                      f"produce them with: {_rerun_command(record, record_path)}")
    state = artifacts.load_torch(record_path.with_name(kept["file"]), kept["sha256"], f"weights of run {run_name}",
                                 _rerun_command(record, record_path))
    if state["config_hash"] != config_hash(record["config"]):
        raise artifacts.ArtifactError(f"weights of run {run_name} were trained with another config "
                                      f"({state['config_hash'][:12]}…, record {config_hash(record['config'])[:12]}…); "
                                      f"produce them with: {_rerun_command(record, record_path)}")
    module, _ = algos.get(record["config"]["algo"])
    agent = module.make_agent(acting_cfg, *state["dims"], torch.device(device))
    agent.loss_module.load_state_dict(state["loss_module"])
    attach_needed(agent, record["config"], module)
    return agent, record


def attach_needed(agent, cfg: dict, module) -> None:
    """Hand a trained method what it takes from the runs it needs (``needs``: e.g. a QRL value guide), through its
    module's ``attach(agent, cfg, {algo: agent})``; a method without the hook needs nothing at training time."""
    if hasattr(module, "attach") and cfg.get("needs"):
        module.attach(agent, cfg, {dep: needed_agent(cfg, dep) for dep in cfg["needs"]})


def rescore(record_path: str | Path, protocols: list[str] | None = None, episodes: int | None = None,
            seed: int | None = None, device: str = "cpu", overrides: Iterable[str] = ()) -> dict:
    """Re-evaluate a finished run's kept policy without retraining (``bench eval``): by default the record's own
    protocols, episode count and evaluation seed, which reproduces its metrics exactly; ``overrides``: evaluation-time
    ``key=value`` settings (e.g. ``model.eval_action=mode`` for MSG)."""
    agent, record = load_agent(record_path, device, overrides)
    cfg = evaluation_overrides(record, overrides)
    torch.set_num_threads(int(cfg["threads"]))
    for protocol in protocols or []:
        evaluate.check_protocol(protocol)
    cfg["eval"]["protocols"] = list(protocols or cfg["eval"]["protocols"])
    cfg["eval"]["seed"] = int(cfg["eval"]["seed"] if seed is None else seed)
    name = record["dataset"]["name"]
    local_ref = datasets.read_manifest(name, cfg["dataset"]["root"])["reference_scores"]["local"]
    return evaluate_all(agent.policy, cfg, get_maze(cfg["maze"]), int(episodes or cfg["eval"]["episodes"]), local_ref,
                        torch.device(device))


PROBED_ALGOS = ("qrl",)  # methods whose loss module has ``distance(s, g)``, the learned state-to-goal distance


def probe_distance(record_paths: Iterable[str | Path]) -> list[dict]:
    """``bench probe``: :func:`critic_probe.probe` of each finished run's kept critic (``loss_module.distance``);
    every record is checked before the first is probed."""
    record_paths = list(record_paths)
    for path in record_paths:
        record = read_record(path)
        if record is None or record.get("status") != "ok":
            raise ConfigError(f"--record {path}: not a finished run's record")
        if record["algo"] not in PROBED_ALGOS:
            raise ConfigError(f"--record {path}: method {record['algo']!r} has no learned state-to-goal distance; "
                              f"valid: a record of {', '.join(PROBED_ALGOS)}")
    probes = []
    for path in record_paths:
        agent, record = load_agent(path)
        agent.loss_module.eval()
        probes.append({"record": str(path), **critic_probe.probe(agent.loss_module.distance, get_maze(record["maze"]))})
    return probes


# ------------------------------------------------------------------------------------------------ backend
def implemented(algo: str | None) -> tuple[bool, str]:
    if not algo:
        return False, "not implemented (no algorithm in the suite: algo is null)"
    try:
        algos.get(algo)
    except (ImportError, ModuleNotFoundError, ValueError) as e:
        return False, f"not implemented ({type(e).__name__}: {e})"
    return True, ""


def deviations(algo: str) -> list[dict]:
    """The method's deviation rows (its module's ``DEVIATIONS``) as a record holds them."""
    module, _ = algos.get(algo)
    return deviations_data.to_dicts(module.DEVIATIONS[algo])


def prepare(specs: list, console) -> None:
    """Build every dataset the runs need, once, here in the parent (jobs running side by side must not race to
    build the same dataset)."""
    needed = {}
    for spec in specs:
        d = spec.cfg.get("dataset") or {}
        needed[(spec.maze, int(d.get("size")), int(d.get("seed", 0)), d.get("root"))] = None
    for maze, size, seed, root in needed:
        console.print(f"dataset {datasets.dataset_name(maze, size, seed)}: checking / building")
        datasets.ensure(maze, size, seed, root=root, quiet=True)
