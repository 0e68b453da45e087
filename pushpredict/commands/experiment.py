"""``pushpredict experiment``: repeat the paper's evaluation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pushpredict_core.errors import ValidationError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "experiment",
        help="repeat the paper's experiments (L1-L3, A, S1-S3) and the real-data R1, R2 with cross-validation",
        description="Run experiments into DIR: results.csv/json, tables.md, plots/, filmstrips/, manifest.json. "
        "An interrupted run resumes from its finished cells.",
    )
    p.add_argument("names", nargs="+", metavar="NAME", help="L1 L2 L3 A S1 S2 S3 R1 R2 or all")
    p.add_argument("--profile", default="quick", choices=("smoke", "quick", "full"))
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--jobs", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--scheduler", default=None, help="address of a Dask distributed scheduler (tcp://host:port)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="compute nothing: report the experiments whose cells are all finished in DIR (e.g. during a long run)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pushpredict.experiments.runner import check_names
    from pushpredict.experiments.runner import run as run_experiments
    from pushpredict.experiments.spec import profile

    if args.jobs < 1:
        raise ValidationError(f"--jobs must be at least 1, got {args.jobs}")
    names = check_names(args.names)
    summary = run_experiments(
        names,
        profile(args.profile),
        Path(args.out),
        jobs=args.jobs,
        scheduler=args.scheduler,
        seed=args.seed,
        progress=not args.json,
        log=(lambda s: None) if args.json else print,
        report_only=args.report_only,
    )
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(f"results in {args.out}/tables.md")
    return 0
