"""The prepared device check (``make gpu-check``): everything a short GPU loan should measure, in one command.

1. The device's GEMM rate (fp32 with TF32 off, TF32, bf16; 8192² on CUDA, 2048² on CPU).
2. Every trained method's ``paper`` update on the device, as its run builds it (the real samplers on synthetic or
   smoke data; the cost does not depend on the data): median ms over repeats, FLOPs (torch's formulas), the FLOP
   bound at the measured fp32 and TF32 rates, peak device memory, and the projected time of the paper run's updates
   (``train.steps`` × median).
3. CPU against the device: one fixed batch, the loss and every gradient on both (the device with TF32 off), the
   largest difference relative to the largest gradient. A loss that draws noise inside (sampled actions, diffusion
   steps) cannot agree draw for draw across devices; it is detected (two CPU evaluations with different seeds differ)
   and reported as stochastic, checked for finiteness only.
4. With ``--runs N``: one short paper-profile run per trained Maze2D method (umaze, ``N`` updates, a curve point at
   the end, a few evaluation episodes): the whole loop on the device.

Writes ``--out`` (default ``results/perf-gpu.md``) and its ``.json``. ``--device cpu`` is the dry mode (a test runs
it): the same code on CPU with paper batches capped at ``--max-batch`` and fewer repeats.

    python -m bench.perf.gpu_check --device cuda --runs 200        # make gpu-check
    python -m bench.perf.gpu_check --device cpu --max-batch 64 --reps 1 --out /tmp/perf-cpu.md
"""
from __future__ import annotations

import argparse
import copy
import json
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDict

from algos import registry
from bench.core import loop
from bench.core.records import atomic_write
from bench.perf.common import MatmulFlops, gemm_peak_gflops, markdown_table, median_ms, sync

MAZE_METHODS = ("gcbc", "qrl", "crl", "msg", "msg_her", "diffuser")
COMPARE_RTOL = 1e-3  # |Δ| / max |value|, fp32 with TF32 off on both sides
# The projection for one H100 before one was measured: an achieved 20 TFLOP/s (a third of its 67 TFLOP/s fp32 peak,
# far below TF32's; these layers are small) and no update under 1 ms (kernel launches). `make gpu-check` replaces it.
ASSUMED_H100_GFLOPS = 20_000.0
ASSUMED_MIN_UPDATE_S = 1e-3


@dataclass
class Case:
    """One method's paper update: its agent and a batch on the device, and the paper run's number of updates."""
    name: str
    config: str
    agent: object
    batch: TensorDict
    paper_steps: int | None  # None: the paper's budget is in epochs of data this check does not have


# ------------------------------------------------------------------------------------------------ the cases
def _cap(batch_size: int, max_batch: int | None) -> int:
    return int(batch_size) if max_batch is None else min(int(batch_size), max_batch)


def maze_case(algo: str, device: str, max_batch: int | None) -> Case:
    """``algo``'s paper agent on the device and one batch from its real sampler (synthetic transitions; Diffuser:
    random windows of large's horizon, its longest), as ``make perf``'s floor group builds them."""
    from bench.perf import floor

    paper_batch = registry.get(algo).profile_table()["paper"]["train"]["batch_size"]
    agent, batch, cfg = floor.quick_agent(algo, profile="paper", device=device,
                                          batch_size=_cap(paper_batch, max_batch))
    maze = floor.DIFFUSER_MAZE if algo == "diffuser" else "umaze"
    return Case(f"{algo} update", f"{maze}, batch {batch.batch_size[0]}, model {json.dumps(cfg.get('model'))[:80]}",
                agent, batch, int(cfg["train"]["steps"]))


def value_recovery_case(method: str, device: str, max_batch: int | None, data_root: Path) -> Case:
    from bench.experiments import value_recovery
    from bench.tasks.mountaincar.mdp import DiscreteMountainCar

    value_recovery.mc_data.ensure("smoke", 0, root=data_root, quiet=True)
    paper = registry.get(method).profile_table()["paper"]
    batch = _cap(paper["train"]["batch_size"], max_batch)
    cfg = value_recovery.resolve(method, "mountaincar", "paper", 0, [f"train.batch_size={batch}"])
    flat, manifest = value_recovery.mc_data.load("smoke", 0, data_root)
    mdp = DiscreteMountainCar(**manifest["grid"])
    torch.manual_seed(0)
    agent, sample = value_recovery.agent_and_batches(cfg, flat, mdp, torch.Generator().manual_seed(0), device)
    return Case(f"{method} update", f"batch {batch}", agent, sample().to(device), int(cfg["train"]["steps"]))


def _largest(steps) -> int:
    """A budget that may be per column (``{layout: steps}``): the largest."""
    return int(max(steps.values()) if isinstance(steps, dict) else steps)


def nav_cases(device: str, max_batch: int | None) -> list[Case]:
    from algos import plan2vec as p2v
    from algos import vae

    size, g = 64, torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (64, size, size), dtype=torch.uint8, generator=g)
    walks = torch.randint(0, 64, (16, 10), generator=g)
    spec = dict(p2v.LOCAL_METRIC["paper"], batch_size=_cap(p2v.LOCAL_METRIC["paper"]["batch_size"], max_batch))
    out = [Case("Plan2Vec local metric update", f"{spec['channels']} ch, batch {spec['batch_size']}, "
                f"{spec['epochs']} epochs of the layout's pairs", p2v.make_local_metric(spec, (size, size), device),
                p2v.PairSampler(images, walks, spec["batch_size"], g).sample().to(device), None)]
    cfg = copy.deepcopy(p2v.PROFILES["paper"])
    cfg["train"]["batch_size"] = _cap(cfg["train"]["batch_size"], max_batch)
    hops = p2v.hop_distances(torch.ones(64, 64, dtype=torch.bool).fill_diagonal_(False))
    graph = p2v.Graph(adjacency=hops == 1, hops=hops, local=hops)
    out.append(Case("Plan2Vec Φ update", f"{cfg['model']['encoder']}, batch {cfg['train']['batch_size']}",
                    p2v.make_agent(cfg, (size, size), device),
                    p2v.make_sampler(cfg, images, walks, graph, g).sample().to(device), _largest(cfg["train"]["steps"])))
    cfg = copy.deepcopy(vae.PROFILES["paper"])
    b = _cap(cfg["train"]["batch_size"], max_batch)
    views = torch.randint(0, 256, (b, 1, size, size), dtype=torch.uint8, generator=g)
    out.append(Case("VAE update", f"{cfg['model']['encoder']} / {cfg['model']['decoder']}, batch {b}",
                    vae.make_agent(cfg, (size, size), device),
                    TensorDict({"image": views.float() / 255}, batch_size=[b]).to(device),
                    _largest(cfg["train"]["steps"])))
    return out


def vip_cases(device: str, max_batch: int | None) -> list[Case]:
    """The representation updates (the policy head is a small MLP on frozen embeddings)."""
    from bench.core.agent import Agent
    from algos import r3m, vip

    g = torch.Generator().manual_seed(0)
    videos = torch.randint(0, 256, (16, 50, 3, 64, 64), dtype=torch.uint8, generator=g)
    lengths = torch.full((16,), 50, dtype=torch.long)
    out = []
    for kind, module in (("vip", vip), ("r3m", r3m)):
        cfg = module.PROFILES["paper"]["repr"]
        torch.manual_seed(0)
        encoder = vip.ConvEncoder(embed_dim=int(cfg["embed_dim"])).to(device)
        if kind == "r3m":
            loss, sample = r3m.R3MLoss(encoder, generator=g), r3m.sample_r3m_batch
        else:
            loss = vip.VIPLoss(encoder, gamma=cfg["gamma"], num_negatives=cfg["num_negatives"], generator=g)
            sample = vip.sample_vip_batch
        b = _cap(cfg["batch_size"], max_batch)
        agent = Agent(loss_module=loss, optimizers=[torch.optim.Adam(encoder.parameters(), lr=float(cfg["lr"]))])
        batch = TensorDict(sample(videos, lengths, b, g), batch_size=[b]).to(device)
        out.append(Case(f"{kind.upper()} representation update", f"embed {cfg['embed_dim']}, batch {b}", agent,
                        batch, int(cfg["steps"])))
    return out


def all_cases(device: str, max_batch: int | None, data_root: Path, only: list[str] | None = None
              ) -> list[tuple[str, Callable[[], Case | list[Case]]]]:
    from bench.experiments import value_recovery

    makers = [(a, lambda a=a: maze_case(a, device, max_batch)) for a in MAZE_METHODS]
    makers += [(m, lambda m=m: value_recovery_case(m, device, max_batch, data_root))
               for m in registry.of_suite(value_recovery.SUITE)]
    makers += [("nav", lambda: nav_cases(device, max_batch)), ("vip", lambda: vip_cases(device, max_batch))]
    return [(name, make) for name, make in makers if not only or name in only]


# ------------------------------------------------------------------------------------------------ measures
def _loss_and_grads(loss_module, batch: TensorDict) -> tuple[torch.Tensor, list[torch.Tensor]]:
    out = loss_module(batch)
    total = sum(out.get(k) for k in out.keys() if isinstance(k, str) and k.startswith("loss_"))
    params = [p for p in loss_module.parameters() if p.requires_grad]
    grads = torch.autograd.grad(total, params, allow_unused=True)
    return total.detach(), [torch.zeros_like(p) if g is None else g.detach() for p, g in zip(params, grads)]


def _relative_difference(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    scale = max(max(float(x.abs().max()) for x in a if x.numel()), 1e-12)
    return max(float((x - y.cpu()).abs().max()) for x, y in zip(a, b) if x.numel()) / scale


def compare_devices(case: Case, device: str) -> dict:
    """The loss and gradients of ``case``'s loss module on CPU and on ``device`` for one batch."""
    module_cpu = copy.deepcopy(case.agent.loss_module).cpu()
    batch_cpu = case.batch.cpu()
    torch.manual_seed(1)
    loss_a, grads_a = _loss_and_grads(module_cpu, batch_cpu)
    torch.manual_seed(2)
    loss_b, grads_b = _loss_and_grads(module_cpu, batch_cpu)
    stochastic = bool(_relative_difference([loss_a.reshape(1)] + grads_a, [loss_b.reshape(1)] + grads_b) > 1e-6)
    module_dev = copy.deepcopy(module_cpu).to(device)
    tf32 = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        torch.manual_seed(1)
        loss_d, grads_d = _loss_and_grads(module_dev, case.batch.to(device))
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32
    finite = bool(torch.isfinite(loss_d).all()) and all(bool(torch.isfinite(g).all()) for g in grads_d)
    diff = _relative_difference([loss_a.reshape(1)] + grads_a, [loss_d.reshape(1).cpu()] + grads_d)
    if stochastic:
        verdict = "stochastic loss: finite" if finite else "FAIL: not finite"
    else:
        verdict = "ok" if finite and diff <= COMPARE_RTOL else f"FAIL (> {COMPARE_RTOL:g})"
    return {"loss_cpu": float(loss_a), "loss_device": float(loss_d), "max_rel_diff": diff, "stochastic": stochastic,
            "verdict": verdict}


def time_case(case: Case, device: str, reps: int, rates: dict) -> dict:
    step = lambda: loop.update(case.agent, case.batch)  # noqa: E731
    with MatmulFlops() as counter:
        step()
    gflop = counter.flops / 1e9
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(device)
    ms = median_ms(step, reps=reps, warmup=1, device=device)
    row = {"name": case.name, "config": case.config, "median_ms": ms, "gflop_per_step": gflop,
           "achieved_gflops": gflop / (ms * 1e-3), "bound_ms_fp32": gflop / rates["fp32"] * 1e3,
           "x_bound_fp32": ms / max(gflop / rates["fp32"] * 1e3, 1e-9),
           "paper_steps": case.paper_steps,
           "projected_updates_h": None if case.paper_steps is None else case.paper_steps * ms / 3.6e6,
           "assumed_h100_updates_h": None if case.paper_steps is None else
           case.paper_steps * max(gflop / ASSUMED_H100_GFLOPS, ASSUMED_MIN_UPDATE_S) / 3600}
    if "tf32" in rates:
        row["bound_ms_tf32"] = gflop / rates["tf32"] * 1e3
    if device.startswith("cuda"):
        row["peak_mem_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return row


def device_rates(device: str, quick: bool) -> dict:
    n = 2048 if device == "cpu" or quick else 8192
    rates = {}
    if device.startswith("cuda"):
        previous = torch.backends.cuda.matmul.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = False
        rates["fp32"] = gemm_peak_gflops(device, n)
        torch.backends.cuda.matmul.allow_tf32 = True
        rates["tf32"] = gemm_peak_gflops(device, n)
        torch.backends.cuda.matmul.allow_tf32 = previous
        rates["bf16"] = gemm_peak_gflops(device, n, dtype=torch.bfloat16)
    else:  # bf16 GEMMs on a CPU without AMX run at a fraction of a GFLOP/s: not a rate any update uses
        rates["fp32"] = gemm_peak_gflops(device, n)
    return rates


def short_runs(device: str, steps: int, data_root: Path, out_dir: Path) -> list[dict]:
    """One paper-profile run per trained Maze2D method on umaze: ``steps`` updates, a curve point at the end."""
    from bench.experiments import maze2d
    from bench.tasks.maze2d import datasets
    from bench.tasks.maze2d.mazes import get_maze

    size = datasets.PROFILE_SIZES["paper"]["umaze"]
    datasets.build(get_maze("umaze"), size, seed=0, root=data_root, quiet=True)
    rows = []
    for algo in MAZE_METHODS:
        cfg = maze2d.resolve(algo, "umaze", "paper", 0, [
            f"device={device}", f"dataset.root={data_root}", f"train.steps={steps}", f"train.eval_every={steps}",
            "train.log_every=50", "eval.episodes=10", "eval.curve_episodes=10", "planner.sampling_steps=8"]
            if algo == "diffuser" else [
            f"device={device}", f"dataset.root={data_root}", f"train.steps={steps}", f"train.eval_every={steps}",
            "train.log_every=50", "eval.episodes=10", "eval.curve_episodes=10"])
        started = time.perf_counter()
        try:
            record = maze2d.run(cfg, out_dir / f"{algo}-umaze-paper-s0.json", quiet=True)
        except Exception as error:  # noqa: BLE001 - the next method's run still gets its turn
            record = {"status": f"error: {type(error).__name__}: {error}"[:300]}
        rows.append({"name": f"{algo} paper run, {steps} updates", "status": record["status"],
                     "wall_s": time.perf_counter() - started, "timing": json.dumps(record.get("timing", {})),
                     "single_goal_success": record.get("metrics", {}).get("single_goal", {}).get("success")})
    return rows


# ------------------------------------------------------------------------------------------------ report
def write_report(out: Path, meta: dict, sections: dict[str, list[dict]]) -> None:
    lines = ["# Device check", "", f"Generated by `{meta['command']}` on {meta['device']} ({meta['when']}); "
             f"torch {meta['torch']}. Medians over {meta['reps']} repeats. Measured GEMM rates (GFLOP/s): "
             + ", ".join(f"{k} {v:,.0f}" for k, v in meta["rates"].items()) + "."]
    if meta.get("max_batch"):
        lines.append(f"Paper batches larger than {meta['max_batch']} are capped there (such a row is not the "
                     "paper's cost; the `config` column gives the batch used).")
    notes = {"updates": "Each method's paper update on the device; `projected_updates_h` = the paper run's "
                        "`train.steps` × the median (updates only: evaluation, data and planning come on top); "
                        "`assumed_h100_updates_h` = the same steps at an assumed "
                        f"{ASSUMED_H100_GFLOPS / 1e3:.0f} TFLOP/s achieved on one H100, at least "
                        f"{ASSUMED_MIN_UPDATE_S * 1e3:.0f} ms per update (a projection, not a measurement).",
             "compare": f"Loss and gradients on CPU and on the device for one batch (TF32 off): `max_rel_diff` is "
                        f"the largest difference over the largest value; pass at ≤ {COMPARE_RTOL:g}.",
             "runs": "Short paper-profile runs on umaze through the whole loop (sampler, updates, evaluation).",
             "errors": "Cases that raised (the check went on with the next one)."}
    for name, rows in sections.items():
        if rows:
            lines += ["", f"## {name}", "", notes.get(name, ""), "", *markdown_table(rows)]
    text = "\n".join(lines) + "\n"
    atomic_write(out, lambda handle: handle.write(text))
    body = json.dumps({"meta": meta, **sections}, indent=1, default=str)
    atomic_write(out.with_suffix(".json"), lambda handle: handle.write(body))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.perf.gpu_check", description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cuda", help="cuda (default), cuda:<i>, or cpu (the dry mode)")
    parser.add_argument("--out", default="results/perf-gpu.md")
    parser.add_argument("--reps", type=int, default=5, help="timed repeats per update (median)")
    parser.add_argument("--max-batch", type=int, default=None, help="cap paper batches (default: none on CUDA, 256 "
                                                                     "on CPU)")
    parser.add_argument("--runs", type=int, default=0, help="updates of one short paper run per Maze2D method "
                                                            "(0: none)")
    parser.add_argument("--only", action="append", help="case(s): a Maze2D or value-recovery method, nav, vip")
    args = parser.parse_args(argv)
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        print(f"--device {device}: this torch build sees no CUDA device; valid here: cpu (the dry mode)",
              file=sys.stderr)
        return 2
    if device != "cpu" and not device.startswith("cuda"):
        print(f"--device {device}: valid: cuda, cuda:<index>, cpu", file=sys.stderr)
        return 2
    if args.reps < 1 or (args.max_batch is not None and args.max_batch < 2) or args.runs < 0:
        print(f"--reps {args.reps} / --max-batch {args.max_batch} / --runs {args.runs}: valid: reps ≥ 1, "
              "max-batch ≥ 2, runs ≥ 0", file=sys.stderr)
        return 2
    max_batch = args.max_batch if args.max_batch is not None else (256 if device == "cpu" else None)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    name = torch.cuda.get_device_name(device) if device.startswith("cuda") else platform.processor() or "cpu"
    rates = device_rates(device, quick=device == "cpu")
    meta = {"command": "python -m bench.perf.gpu_check " + " ".join(argv if argv is not None else sys.argv[1:]),
            "device": f"{device} ({name})", "torch": torch.__version__, "reps": args.reps, "rates": rates,
            "max_batch": max_batch, "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    sections: dict[str, list[dict]] = {"updates": [], "compare": [], "runs": [], "errors": []}
    out = Path(args.out)
    with tempfile.TemporaryDirectory() as scratch:
        data_root = Path(scratch) / "datasets"
        cases = all_cases(device, max_batch, data_root, args.only)
        with Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn()) as progress:
            bar = progress.add_task("device check: updates", total=len(cases))
            for label, make in cases:
                progress.update(bar, description=f"device check: {label}")
                try:  # one case's failure is a row of the report, not the end of a short GPU loan
                    made = make()
                    for case in made if isinstance(made, list) else [made]:
                        sections["compare"].append({"name": case.name, **compare_devices(case, device)})
                        sections["updates"].append(time_case(case, device, args.reps, rates))
                        sync(device)
                except Exception as error:  # noqa: BLE001 - reported, counted as a failure, the next case runs
                    sections["errors"].append({"name": label, "error": f"{type(error).__name__}: {error}"[:400]})
                write_report(out, meta, sections)  # what is measured so far survives a timeout
                progress.advance(bar)
        if args.runs:
            sections["runs"] = short_runs(device, args.runs, data_root, Path(scratch) / "runs")
    write_report(out, meta, sections)
    failed = [r["name"] for r in sections["compare"] if r["verdict"].startswith("FAIL")]
    failed += [r["name"] for r in sections["runs"] if r["status"] != "ok"]
    failed += [f"{r['name']} (error)" for r in sections["errors"]]
    print(f"wrote {out}" + (f"; FAILED: {', '.join(failed)}" if failed else "; every check passed"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
