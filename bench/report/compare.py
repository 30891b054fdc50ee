"""``bench compare``: a suite's cells now against the same cells at an earlier git revision, to see what a change
moved (a fidelity rerun, a new default) and whether the move is beyond the seeds' spread.

Both sides are read the same way: the records under ``results/runs/<suite>/`` (now: the working tree; before:
``git show <revision>:<path>``, brought to the current schema by bench.core.migrate), ok records only, one value per
run and protocol of the suite's metric. "After" holds only the records rerun since the revision unless
``--all-records``. A cell is mean ± sample std over seeds; ``shift`` is (after − before) over
the pooled std ``sqrt((s_b² + s_a²) / 2)``, blank when either side has fewer than two seeds. Reads records only.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
from pathlib import Path

from bench.core.config import check_existing_folder
from bench.core.migrate import migrate_record
from bench.report.tables import cell_stats, load_records, scores
from bench.suites import suite as suites


def records_at(revision: str, suite: str, results_dir: str | Path = "results") -> list[dict]:
    """Ok records of ``suite`` as committed at ``revision`` (current schema), read with git, not checked out."""
    root = (Path(results_dir) / "runs" / suite).resolve()
    try:
        top = _git(root.parent.parent, "rev-parse", "--show-toplevel").strip()
        listing = _git(top, "ls-tree", "-r", "--name-only", revision, "--", str(root.relative_to(top))).split()
        results_rel = Path(results_dir).resolve().relative_to(top)
    except subprocess.CalledProcessError as error:
        raise ValueError(f"--against: {revision!r} is not a git revision of the repository holding {root} "
                         f"({error.stderr.strip()})") from None
    out = []
    for path in listing:
        if not path.endswith(".json") or ".work/" in path or path.endswith(".failed.json"):
            continue
        text = _git(top, "show", f"{revision}:{path}")
        try:
            rec = migrate_record(json.loads(text))
        except (json.JSONDecodeError, ValueError):
            continue  # not a record (or one no migration reads): the comparison is over records only
        if rec.get("status") == "ok":
            rec["_path"] = str(Path(path).relative_to(results_rel))  # as load_records names it
            out.append(rec)
    return out


def _git(where, *args: str) -> str:
    return subprocess.run(["git", "-C", str(where), *args], check=True, capture_output=True, text=True).stdout


def _pooled_shift(before: tuple, after: tuple) -> float:
    (mb, sb, nb), (ma, sa, na) = before, after
    if nb < 2 or na < 2:
        return float("nan")
    pooled = math.sqrt((sb ** 2 + sa ** 2) / 2)
    return (ma - mb) / pooled if pooled > 0 else float("nan")


def compare(suite_name: str, revision: str, methods: list[str] | None = None, results_dir: str | Path = "results",
            profile: str = "quick", changed_only: bool = True) -> list[dict]:
    """One row per (method, maze, setting) present on either side: before/after (mean, std, n) and the shift.
    ``changed_only``: "after" counts only the records rerun since the revision (config hash or metrics differ from
    the revision's record at the same path, or new), so that a half-finished rerun is not mixed with the records
    it has not replaced yet."""
    suite = suites.load_suite(suite_name)
    if profile not in suite["profiles"]:
        raise ValueError(f"--profile: unknown profile {profile!r}; valid: {', '.join(suite['profiles'])}")
    check_existing_folder(f"--results-dir {results_dir}", results_dir)
    metric = suite.get("metric", "normalized_d4rl")
    known = [m["method"] for m in suite["methods"] if m["method"]]
    wanted = methods or known
    unknown = [m for m in wanted if m not in known]
    if unknown:
        raise ValueError(f"--methods: {', '.join(unknown)} not in suite {suite_name} (valid: {', '.join(known)})")
    now, _ = load_records(results_dir, suite_name)
    then = records_at(revision, suite_name, results_dir)
    now = [r for r in now if r.get("status") == "ok" and r.get("profile") == profile]
    then = [r for r in then if r.get("profile") == profile]
    if changed_only:
        old = {r["_path"]: (r.get("config_hash"), r.get("metrics")) for r in then}
        now = [r for r in now if old.get(r["_path"]) != (r.get("config_hash"), r.get("metrics"))]
    rows = []
    for name in wanted:
        for column in suite["columns"]:
            for setting in suite["settings"]:
                before = cell_stats(scores(then, name, column, setting["protocol"], metric))
                after = cell_stats(scores(now, name, column, setting["protocol"], metric))
                if before[2] == 0 and after[2] == 0:
                    continue
                rows.append({"method": name, "column": column, "setting": setting["name"], "before": before,
                             "after": after, "shift": _pooled_shift(before, after)})
    return rows


def _cell(stat: tuple) -> str:
    mean, std, n = stat
    if n == 0:
        return "—"
    return f"{mean:.1f} ({n})" if n < 2 else f"{mean:.1f} ± {std:.1f} ({n})"


def markdown(rows: list[dict], revision: str) -> str:
    lines = [f"| method | column | setting | before ({revision}) | after | shift / pooled std |", "|---|---|---|---|---|---|"]
    for r in rows:
        shift = "" if math.isnan(r["shift"]) else f"{r['shift']:+.1f}"
        lines.append(f"| {r['method']} | {r['column']} | {r['setting']} | {_cell(r['before'])} | {_cell(r['after'])} "
                     f"| {shift} |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--suite", required=True, help=f"suite name ({', '.join(suites.available_suites())})")
    parser.add_argument("--against", required=True, metavar="REVISION", help="git revision of the 'before' records")
    parser.add_argument("--methods", help="comma list of registry names (default: every method of the suite)")
    parser.add_argument("--profile", default="quick", help="profile of the records compared (default quick)")
    parser.add_argument("--results-dir", default="results")
    parser.add_argument("--all-records", action="store_true",
                        help="'after' = every record now (default: only those rerun since the revision)")
    return parser


def main(args: argparse.Namespace) -> int:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    rows = compare(args.suite, args.against, methods, args.results_dir, args.profile,
                   changed_only=not args.all_records)
    print(markdown(rows, args.against))
    return 0
