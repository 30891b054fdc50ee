"""Speed of full Contrastive RL and MSG updates (forward, backward, optimizer steps, target update).

``run(quick) -> list[dict]``, one row per configuration: ``name``, ``config``, ``median_ms``, ``steps_per_s``,
``gflop_per_step`` (matmul FLOPs of one full update counted with torch's flop formulas, ``MatmulFlops``),
``achieved_gflops``, ``peak_gflops`` (the median of 4096² fp32 — or bf16 for bf16 rows — matmuls timed in the same interleaved
rounds, same thread count) and ``frac_of_peak`` = achieved / peak; ``x_flop_bound`` = median time / FLOP-bound time = 1/frac.
Batches are synthetic (the cost of these losses does not depend on the data). MSG rows time the post-warm-up
(LCB) actor phase, the more expensive one.

    python -m bench.perf.crl_msg [--quick] [--threads N] [--json PATH]

"msg/paper" is MSG-64 (the paper's 64 critics, (256,256,256), batch 256); "msg/quick" is the quick profile, which
differs from paper only in its 8 critics (see algos/msg.py). ``--quick`` times fp32 rows only, 3 rounds.
"""
from __future__ import annotations

import argparse
import copy
import json
import time

import torch

from tensordict import TensorDict

from algos import crl, msg
from bench.perf.common import MatmulFlops, gemm_peak_gflops
from bench.core.loop import update


def _median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def _timeit(fn, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return _median(times)


def _batch(b: int, device="cpu") -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {"observation": torch.randn(b, 4, generator=g), "action": torch.rand(b, 2, generator=g) * 2 - 1,
         ("next", "observation"): torch.randn(b, 4, generator=g), "goal": torch.randn(b, 4, generator=g),
         "goal_next_reached": torch.rand(b, 1, generator=g) < 0.05},
        [b], device=device)


def _update_fn(agent, td):
    return lambda: update(agent, td)


def _cfg(module, profiles, algo, profile, **model):
    cfg = copy.deepcopy(profiles[profile])
    cfg["method"] = algo
    cfg["model"].update(model)
    return cfg


def _prepare(name, cfg):
    module = crl if cfg["method"] == "crl" else msg
    torch.manual_seed(0)
    agent = module.make_agent(cfg, 4, 4, 2, "cpu")
    if cfg["method"] != "crl":
        agent.on_step(cfg["loss"]["bc_steps"])  # time the LCB actor phase
    step = _update_fn(agent, _batch(cfg["train"]["batch_size"]))
    step()
    with MatmulFlops() as fc:
        step()
    return {"name": name, "cfg": cfg, "step": step, "gflop": fc.flops / 1e9, "times": []}


def run(quick: bool = False) -> list[dict]:
    """Builds every configuration, then times them in interleaved rounds (one timed update of each configuration
    per round, plus one 4096² matmul per dtype), so that the shared machine's load hits all rows alike; medians."""
    rounds = 3 if quick else 7
    jobs = []
    for prof in (["quick"] if quick else ["paper", "quick"]):
        for ac, impl in [(None, "batched"), ("bf16", "batched"), (None, "loop")]:
            if quick and ac is not None:
                continue
            jobs.append((f"crl/{prof}/{impl}", _cfg(crl, crl.PROFILES, "crl", prof, autocast=ac, ensemble_impl=impl)))
    for prof in ["paper", "quick"]:
        for impl in ["batched", "loop"]:
            for ac in [None, "bf16"]:
                if quick and ac is not None:
                    continue
                jobs.append((f"msg/{prof}/{impl}", _cfg(msg, msg.PROFILES, "msg", prof, autocast=ac,
                                                        ensemble_impl=impl)))
    if not quick:  # the goal-conditioned variant costs about the same; one row shows it
        jobs.append(("msg_her/paper/loop", _cfg(msg, msg.HER_PROFILES, "msg_her", "paper", ensemble_impl="loop")))
    preps = [_prepare(name, cfg) for name, cfg in jobs]
    peaks = {"fp32": [], "bf16": []}
    for _ in range(rounds):
        peaks["fp32"].append(gemm_peak_gflops(dtype=torch.float32, reps=1))
        peaks["bf16"].append(gemm_peak_gflops(dtype=torch.bfloat16, reps=1))
        for p in preps:
            t0 = time.perf_counter()
            p["step"]()
            p["times"].append(time.perf_counter() - t0)
    rows = []
    for p in preps:
        cfg, m = p["cfg"], p["cfg"]["model"]
        dtype = "bf16" if m.get("autocast") == "bf16" else "fp32"
        t, peak = _median(p["times"]), _median(peaks[dtype])
        achieved = p["gflop"] / t
        rows.append({"name": p["name"], "config": {"batch": cfg["train"]["batch_size"], **{k: m[k] for k in sorted(m)}},
                     "dtype": dtype, "median_ms": round(t * 1e3, 2), "steps_per_s": round(1 / t, 2),
                     "gflop_per_step": round(p["gflop"], 3), "achieved_gflops": round(achieved, 1),
                     "peak_gflops": round(peak, 1), "peak_gflops_max": round(max(peaks[dtype]), 1),
                     "frac_of_peak": round(achieved / peak, 3), "x_flop_bound": round(peak / achieved, 2),
                     "rounds": rounds, "threads": torch.get_num_threads()})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = run(args.quick)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    cols = ["name", "dtype", "median_ms", "steps_per_s", "gflop_per_step", "achieved_gflops", "peak_gflops",
            "peak_gflops_max", "frac_of_peak", "x_flop_bound"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols), "|", {k: r["config"][k] for k in r["config"]
                                                           if k in ("batch", "num_critics", "hidden", "critic_hidden",
                                                                    "ensemble_impl")})
    return rows


if __name__ == "__main__":
    main()
