"""``pumhil campaign SPEC.yaml``: validate, run on the executor, write the table and figures.

Its parser is built with every ``pumhil`` command's: this module imports only the standard
library at the top (not even the config loader), the rest when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pumhil.offline.campaign.plan import Plan

DEFAULT_OUT = Path("runs") / "campaigns"
EXECUTORS = ("local", "dask")  # executors.EXECUTORS (a test holds them equal)


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The ``campaign`` subcommand; the CLI adds ``--stage`` and ``--set``."""
    p = sub.add_parser(
        "campaign", help="Monte Carlo and grid sweeps of the offline simulation, on all cores or a Dask cluster",
        description="Run a campaign file (configs/campaigns/*.yaml): every combination of its experiments, "
                    "controllers, seeds, latencies and grid values, and its Monte Carlo draws of stage and "
                    "truth keys, each one simulation as pumhil compare's. Writes results.csv (one row per "
                    "run), campaign.json (the columns), summary.md and figures (docs/campaigns.md).")
    p.add_argument("spec", metavar="SPEC.yaml", help="the campaign file")
    p.add_argument("--out", metavar="DIR", help="results folder (default runs/campaigns/<UTC time>-<spec name>)")
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="local: a process pool on this machine (default); dask: a Dask cluster (--scheduler)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="--executor dask: the scheduler, e.g. tcp://HOST:8786")
    p.add_argument("--jobs", "-j", type=int, metavar="N",
                   help="--executor local: parallel simulations (default: every CPU this process may use)")
    p.add_argument("--check", action="store_true", help="only validate the campaign and count its runs")
    p.add_argument("--no-plots", action="store_true", help="the table and summary.md only, no figures")
    p.set_defaults(func=main)
    return p


def out_dir(given: str | None, spec_path: str, now: datetime) -> Path:
    """``--out``, or ``runs/campaigns/<UTC time>-<spec name>`` (``-2``, ... when taken). It
    is created now, before any run: a folder that cannot be written is exit 2, not an error
    at the end. An existing folder must be empty: results are never overwritten."""
    from pumhil.config.schema import ConfigError

    if given is not None:
        p = Path(given)
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise ConfigError("--out", given, "exists and is not an empty folder: results are never overwritten")
        candidates = [p]
    else:
        base = DEFAULT_OUT / f"{now.strftime('%Y%m%dT%H%M%SZ')}-{Path(spec_path).stem}"
        candidates = [base] + [base.with_name(f"{base.name}-{i}") for i in range(2, 100)]
    for c in candidates:
        try:
            c.mkdir(parents=True, exist_ok=given is not None)
            return c
        except FileExistsError:
            continue
        except OSError as exc:
            raise ConfigError("--out", str(c), f"cannot create the folder: {exc.strerror or exc}") from None
    raise ConfigError("--out", str(candidates[0]), "every default name is taken: give --out")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pumhil")
    except PackageNotFoundError:  # a checkout that was never installed
        return "unknown (not installed)"


def _meta(p: Plan, args: Any, started: datetime, wall_s: float, jobs: int | None) -> dict[str, Any]:
    from pumhil.offline.campaign.table import legend

    spec = p.spec
    return {"spec": spec.source, "description": spec.description, "runs": len(p.runs),
            "executor": args.executor, "jobs": jobs, "scheduler": args.scheduler,
            "started_utc": started.isoformat(timespec="seconds"), "wall_s": round(wall_s, 3),
            "pumhil": _version(), "columns": legend(p)}


def main(args: Any) -> int:
    from pumhil.offline.campaign import table as tbl
    from pumhil.offline.campaign.executors import check_executor, default_jobs, execute
    from pumhil.offline.campaign.plan import plan
    from pumhil.offline.campaign.spec import load_campaign
    from pumhil.offline.progress import Reporter

    spec = load_campaign(args.spec)
    the_plan = plan(spec, args.stage, args.overrides)
    n = len(the_plan.runs)
    if args.check:
        print(f"{spec.source}: {n} runs, every one valid")
        return 0
    check_executor(args.executor, args.jobs, args.scheduler)
    jobs = (args.jobs or default_jobs()) if args.executor == "local" else None
    started = datetime.now(UTC)
    out = out_dir(args.out, args.spec, started)
    t0 = time.perf_counter()
    try:
        with Reporter("campaign") as progress:
            outcomes = execute(the_plan.tasks, args.executor, jobs=args.jobs, scheduler=args.scheduler,
                               progress=progress)
    except BaseException:
        if not any(out.iterdir()):
            out.rmdir()  # nothing was written: leave no empty folder behind
        raise
    wall_s = time.perf_counter() - t0
    table = tbl.rows(the_plan, outcomes)
    tbl.write_csv(out / "results.csv", tbl.columns(the_plan), table)
    (out / "campaign.json").write_text(json.dumps(_meta(the_plan, args, started, wall_s, jobs), indent=2) + "\n")
    text = tbl.summary_markdown(table)
    figures: list[str] = []
    if not args.no_plots:
        from pumhil.offline.campaign.plots import draw_all

        figures = [p.name for p in draw_all(table, spec, out)]
    (out / "summary.md").write_text(_summary_md(spec.source, spec.description, n, wall_s, text, figures))
    print(text, end="")
    print(f"{n} runs in {wall_s:.1f} s ({args.executor}); wrote {out}/results.csv, campaign.json, summary.md"
          + (f" and {len(figures)} figure{'s' if len(figures) > 1 else ''}" if figures else ""))
    sys.stdout.flush()
    return 0


def _summary_md(source: str, description: str, n: int, wall_s: float, text: str, figures: list[str]) -> str:
    head = f"# Campaign {Path(source).stem}\n\n" + (f"{description}\n\n" if description else "")
    head += (f"{n} runs of `{source}`, {wall_s:.1f} s. Per experiment and controller, eq (33) over the stable "
             f"runs, µm (the whole table: results.csv; its columns: campaign.json).\n\n")
    return head + text + "".join(f"\n![{f}]({f})\n" for f in figures)


__all__ = ["add_parser", "main", "out_dir"]
