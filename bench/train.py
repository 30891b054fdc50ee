"""The one offline training loop: any algorithm's `Agent` (TorchRL loss modules) on a goal-conditioned sampler.

``run(cfg, record_path)``: seed → load the verified dataset → sample → ``loss_module(batch)`` → one backward of the
summed ``loss_*`` terms → every optimizer, every target updater → periodic evaluation and checkpoints → final
evaluation under every protocol → an atomic result record. A NaN/inf loss stops the run and marks it failed with
the step; nothing already written is overwritten by a failure.
"""
from __future__ import annotations

import os
import platform
import random
import shutil
import time
from pathlib import Path

import numpy as np
import torch

import algos
from bench import datasets, evaluate
from bench.records import SCHEMA_VERSION, config_hash, package_versions, write_json_atomic
from bench.mazes import get_maze
from bench.replay import GoalConditionedSampler


class NonFiniteLoss(RuntimeError):
    def __init__(self, step: int, key: str):
        super().__init__(f"{key} is not finite at step {step}")
        self.step, self.key = step, key


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def resolve_goal_specs(cfg: dict) -> dict[str, dict]:
    """``{"kind": "eval_goal"}`` becomes the maze's fixed single-goal xy."""
    maze = get_maze(cfg["maze"])
    goals = {}
    for name, spec in cfg["sampler"]["goals"].items():
        if spec.get("kind") == "eval_goal":
            spec = {"kind": "fixed", "xy": maze.cell_to_xy(maze.eval_goal_cell).tolist()}
        goals[name] = spec
    return goals


def make_logger(cfg: dict, work_dir: Path):
    backend = cfg["logger"]["backend"]
    name = f"{cfg['algo']}-{cfg['maze']}-{cfg['profile']}-seed{cfg['seed']}"
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=name, log_dir=str(work_dir / "logs"))
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name=name, log_dir=str(work_dir / "logs"))
    if backend == "wandb":
        from torchrl.record.loggers import WandbLogger

        return WandbLogger(exp_name=name, project="gcrl-bench", config=cfg)
    if backend == "none":
        return None
    raise ValueError(f"unknown logger backend {backend!r}; valid: csv, tensorboard, wandb, none")


def evaluate_all(agent, cfg: dict, episodes: int, local_ref: dict, device) -> dict:
    agent.policy.eval()
    metrics = {}
    for protocol in cfg["eval"]["protocols"]:
        metrics[protocol] = evaluate.evaluate(agent.policy, cfg["maze"], protocol, episodes, seed=cfg["eval"]["seed"],
                                              local_ref=local_ref, device=device)
    agent.policy.train()
    return metrics


def update(agent, batch):
    """One gradient step: sum the ``loss_*`` terms, one backward, every optimizer, every target updater.

    Returns ``(out, loss_keys, total)`` (the loss module's TensorDict, the summed keys, the summed loss)."""
    out = agent.loss_module(batch)
    loss_keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
    total = sum(out.get(k) for k in loss_keys)
    for opt in agent.optimizers:
        opt.zero_grad(set_to_none=True)
    total.backward()
    for opt in agent.optimizers:
        opt.step()
    for updater in agent.target_updaters:
        updater.step()
    return out, loss_keys, total


def _curve_point(step: int, metrics: dict) -> dict:
    point = {"step": step}
    for protocol, values in metrics.items():
        for key in ("normalized_d4rl", "success"):
            if key in values:
                point[f"eval/{protocol}/{key}"] = values[key]
    return point


def _checkpoint_path(work_dir: Path) -> Path:
    return work_dir / "checkpoint.pt"


def _save_checkpoint(work_dir: Path, step: int, agent, sampler, curve: list, cfg_hash: str) -> None:
    path = _checkpoint_path(work_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"step": step, "agent": agent.state_dict(), "sampler_rng": sampler.generator.get_state(),
                "torch_rng": torch.get_rng_state(), "curve": curve, "config_hash": cfg_hash}, tmp)
    os.replace(tmp, path)


def run(cfg: dict, record_path: str | Path, quiet: bool = False) -> dict:
    """Train and evaluate one configuration; write and return its result record."""
    record_path = Path(record_path)
    work_dir = record_path.with_name(record_path.stem + ".work")
    cfg_hash = config_hash(cfg)
    device = torch.device(cfg["device"])
    torch.set_num_threads(int(cfg["threads"]))
    seed_everything(cfg["seed"])
    started = time.perf_counter()

    for protocol in cfg["eval"]["protocols"]:
        evaluate.check_protocol(protocol)
    name = datasets.dataset_name(cfg["maze"], int(cfg["dataset"]["size"]), int(cfg["dataset"]["seed"]))
    data = datasets.load(name, device=device, root=cfg["dataset"]["root"])
    manifest = datasets.read_manifest(name, cfg["dataset"]["root"])
    local_ref = manifest["reference_scores"]["local"]

    module, _ = algos.get(cfg["algo"])
    obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
    agent = module.make_agent(cfg, obs_dim, obs_dim, act_dim, device)
    train = cfg["train"]
    sampler = GoalConditionedSampler(data, resolve_goal_specs(cfg), train["batch_size"], seed=cfg["seed"],
                                     success_radius=cfg["sampler"]["success_radius"], device=device)
    del data

    start_step, curve = 0, []
    checkpoint = _checkpoint_path(work_dir)
    if checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        if state["config_hash"] == cfg_hash:
            agent.load_state_dict(state["agent"])
            sampler.generator.set_state(state["sampler_rng"])
            torch.set_rng_state(state["torch_rng"])
            start_step, curve = state["step"], state["curve"]
    if start_step == 0 and (work_dir / "logs").exists():
        shutil.rmtree(work_dir / "logs")  # a fresh run: logs of an earlier (other-config) run must not be appended to
    logger = make_logger(cfg, work_dir)

    record = {"schema": SCHEMA_VERSION, "status": "running", "algo": cfg["algo"], "maze": cfg["maze"],
              "profile": cfg["profile"], "seed": cfg["seed"], "config": cfg, "config_hash": cfg_hash,
              "dataset": {"name": name, "flat_sha256": manifest["flat_sha256"]}, "metrics": {}, "curve": curve,
              "failure": None, "versions": package_versions(), "device": device_description(device),
              "threads": int(cfg["threads"]), "resumed_from_step": start_step}
    losses_sum: dict[str, torch.Tensor] = {}
    first_bad = torch.full((), -1, dtype=torch.long, device=device)
    steps, log_every = int(train["steps"]), max(int(train["log_every"]), 1)
    eval_every, checkpoint_every = int(train["eval_every"]), int(train.get("checkpoint_every", 0))

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    progress = Progress(TextColumn(f"[bold]{cfg['algo']}[/] {cfg['maze']} s{cfg['seed']}"), BarColumn(),
                        MofNCompleteColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                        disable=quiet)
    step = start_step
    try:
        with progress:
            task = progress.add_task("train", total=steps, completed=start_step, info="")
            for step in range(start_step, steps):
                out, loss_keys, total = update(agent, sampler.sample())
                if agent.on_step is not None:
                    agent.on_step(step + 1)
                first_bad = torch.where((first_bad < 0) & ~torch.isfinite(total.detach()),
                                        torch.full_like(first_bad, step), first_bad)
                for key in out.keys():
                    if isinstance(key, str):
                        value = out.get(key).detach()
                        if value.numel() == 1:
                            losses_sum[key] = losses_sum.get(key, 0.0) + value.float()
                if (step + 1) % log_every == 0 or step + 1 == steps:
                    bad_step = int(first_bad)  # one host sync per log interval
                    if bad_step >= 0:
                        bad = [k for k in loss_keys if not torch.isfinite(out.get(k)).all()] or ["loss"]
                        raise NonFiniteLoss(bad_step, bad[0])
                    count = (step % log_every) + 1
                    point = {"step": step + 1, **{k: float(v) / count for k, v in losses_sum.items()}}
                    losses_sum = {}
                    if logger is not None:
                        for key, value in point.items():
                            if key != "step":
                                logger.log_scalar(key, value, step=step + 1)
                    curve.append(point)
                    shown = ", ".join(f"{k}={point[k]:.3g}" for k in loss_keys[:3])
                    progress.update(task, completed=step + 1, info=shown)
                if eval_every and (step + 1) % eval_every == 0 and step + 1 < steps:
                    metrics = evaluate_all(agent, cfg, cfg["eval"]["curve_episodes"], local_ref, device)
                    point = _curve_point(step + 1, metrics)
                    curve.append(point)
                    if logger is not None:
                        for key, value in point.items():
                            if key != "step":
                                logger.log_scalar(key, value, step=step + 1)
                if checkpoint_every and (step + 1) % checkpoint_every == 0:
                    _save_checkpoint(work_dir, step + 1, agent, sampler, curve, cfg_hash)
        record["metrics"] = evaluate_all(agent, cfg, cfg["eval"]["episodes"], local_ref, device)
        record["curve"].append(_curve_point(steps, record["metrics"]))
        record["status"] = "ok"
    except NonFiniteLoss as error:
        record["status"] = "failed"
        record["failure"] = {"step": error.step, "reason": str(error)}
    # On Ctrl-C nothing new is saved: an interrupt can land mid-update; the last periodic checkpoint is consistent.
    record["wall_time_s"] = time.perf_counter() - started
    record["train_steps_done"] = step + 1 if record["status"] == "ok" else record["failure"]["step"]
    target = record_path
    if record["status"] != "ok" and record_path.exists():
        target = record_path.with_name(record_path.stem + ".failed.json")  # never replace an existing record
    write_json_atomic(target, record)
    if record["status"] == "ok" and checkpoint.exists():
        checkpoint.unlink()
    return record
