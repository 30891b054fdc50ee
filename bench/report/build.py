"""``bench report``: the tidy CSV and the Markdown report of a suite, from its result records only.

Reads ``<results>/runs/<suite>/**/*.json`` (records of the current schema; records of another schema and unreadable
files are listed, never mixed in), the suite definition (bench/suites/<suite>.json) and the seed document's table
(``seed_table``, under bench/report/data/). It never imports an algorithm or opens a dataset: whether a method is
"not implemented" is decided from the registry (``algos.registry``) and whether its module file exists; each method's
deviation rows and the setting's differences come from the records only (the runner stores them as
``bench.core.deviations`` rows).

Outputs:
- ``<results>/<suite>.csv``: tidy, one row per run x protocol x scalar metric;
- ``<results>/<suite>.md``: the seed's table layout for one profile (rows = methods, columns = setting x maze, cells
  ``mean ± std (n seeds)``, best of ours per column in bold, the seed's published value beside each cell, per-setting
  averages computed as in the seed: the mean over mazes of the per-maze means), IQM and mean with stratified-bootstrap
  95 % CIs (bench/report/stats.py), learning curves and a bar chart (PNG under ``<results>/figures/<suite>/``), a header
  (profile, seeds, hardware, versions, total compute, the commands that regenerate it) and a deviations section.
  The leaderboard is the largest profile on disk (paper > quick > smoke); another profile's report and CSV are
  ``<results>/<suite>-<profile>.md`` / ``.csv``, so a smoke sweep never rewrites the committed leaderboard.

Every suite names its ``columns`` and their ``column_noun`` (maze, task, layout); suites laid out otherwise use the
same tables through a few optional keys: ``column_labels`` (column headers), ``group_label`` (a column showing each
method's ``group``), ``seed_table_layout`` (a seed table with other column names, mapped onto
setting/maze/method/mean/std by :func:`canonical_seed_table`, each method's row chosen by its ``seed_row``) and a
method's ``label`` (what the report calls it: a template filled from its records' config, e.g.
``"MSG (#critic={model.num_critics})"``; its ``display`` stays the name the seed table and the runner use). The
setting's differences are the ``DIFFERENCES`` rows of the suite's ``backend``, as the runs recorded them.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from bench.suites import suite as suites
from bench.report.markdown import markdown
from bench.report.tables import BOOTSTRAP_REPS, load_records, load_seed_table, write_reports

def generate(suite_name: str, results_dir: str | Path = "results", profile: str | None = None, console=None,
             reps: int = BOOTSTRAP_REPS) -> dict:
    """Write the suite's Markdown and tidy CSV report(s) (``bench.report.tables.write_reports``: the largest profile
    on disk is ``<suite>.md``, another profile's is ``<suite>-<profile>.md``); returns their paths."""
    suite = suites.load_suite(suite_name)
    if suite.get("report"):  # a suite laid out otherwise than method × column × setting (value_recovery)
        if profile is not None:
            suites.check_profile(suite, profile)
        return importlib.import_module(suite["report"]).generate(suite, results_dir, profile)
    if profile is not None:
        suites.check_profile(suite, profile)
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    records, problems = load_records(results_dir, suite["name"])
    seed = load_seed_table(suite)
    out = write_reports(suite, results_dir, records, profile, lambda p, recs, others: markdown(
        suite, p, recs, problems, seed, results_dir, others, reps=reps))
    if console is not None and (problems["corrupt"] or problems["schema"]):
        console.print(f"[yellow]{len(problems['corrupt'])} unreadable and {len(problems['schema'])} other-schema "
                      f"record(s) not used (listed in the report)")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--suite", required=True, help=f"suite name ({', '.join(suites.available_suites())})")
    parser.add_argument("--results-dir", default="results")
    parser.add_argument("--profile", default=None,
                        help="profile of the main report (default: the largest on disk: paper > quick > smoke)")
    return parser


def main(args: argparse.Namespace, console=None) -> int:
    from rich.console import Console

    console = console or Console(stderr=True)
    runs = Path(args.results_dir) / "runs" / args.suite
    try:
        suites.load_suite(args.suite)
        if not any(runs.rglob("*.json")) if runs.is_dir() else True:  # before anything is written
            raise suites.UsageError(f"no records of suite {args.suite} under {runs}; run the suite first "
                                    f"(python -m bench sweep --suite {args.suite}) or give --results-dir")
        out = generate(args.suite, args.results_dir, profile=args.profile, console=console)
    except suites.UsageError as e:
        print(f"error: {e}", file=sys.stderr)  # one line, not wrapped to the terminal
        return 2
    except OSError as e:  # full or read-only: the files there are the previous whole ones (atomic writes)
        print(f"error: the report could not be written to {args.results_dir} ({e.strerror or e}); the previous report "
              f"files are intact", file=sys.stderr)
        return 1
    console.print(f"{out['records']} records -> {out['markdown']} and {out['csv']}")
    for p, path in out["markdowns"].items():
        if path != out["markdown"]:
            console.print(f"  profile {p}: {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(add_arguments(argparse.ArgumentParser(prog="bench report")).parse_args()))
