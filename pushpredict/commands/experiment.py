"""``pushpredict experiment``: repeat the paper's evaluation."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pushpredict_core.errors import ValidationError
from pushpredict_data.outputs import check_folder_output, sigterm_as_interrupt

MAX_JOBS = 256
#: Seconds to wait for the Dask scheduler's port to accept a connection.
SCHEDULER_CONNECT_TIMEOUT = 5.0


def check_scheduler(address: str) -> None:
    """``tcp://host:port`` whose port accepts a connection now (else one line, exit 2)."""
    import socket
    from urllib.parse import urlsplit

    try:
        u = urlsplit(address)
        host, port = u.hostname, u.port
    except ValueError as exc:
        raise ValidationError(f"--scheduler: '{address}' is not tcp://host:port ({exc})") from exc
    if u.scheme not in ("tcp", "tls") or not host or port is None:
        raise ValidationError(f"--scheduler: '{address}' is not tcp://host:port")
    try:
        with socket.create_connection((host, port), timeout=SCHEDULER_CONNECT_TIMEOUT):
            pass
    except OSError as exc:
        raise ValidationError(
            f"--scheduler: cannot connect to {host}:{port} ({exc.strerror or exc})"
        ) from exc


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
    p.add_argument(
        "--scheduler",
        default=None,
        help="address of a Dask distributed scheduler (tcp://host:port; must be reachable at start)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--world-engine",
        default="pybullet",
        help="physics engine simulating every dataset (the reality): pybullet (default) or mujoco; "
        "the physics baseline stays PyBullet, tuned on the training pushes",
    )
    p.add_argument(
        "--variants",
        default=None,
        help="comma-separated variant labels to run and report (e.g. 'physics,static,HYBRID-KDEF-GA quat LB+C'; "
        "default: every variant of the experiments)",
    )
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

    if not 1 <= args.jobs <= MAX_JOBS:
        raise ValidationError(f"--jobs must be in 1..{MAX_JOBS}, got {args.jobs}")
    if not 0 <= args.seed < 2**63:
        raise ValidationError(f"--seed must be in 0..2**63-1, got {args.seed}")
    from rig_sim.mujoco_rig import check_engine

    check_engine(args.world_engine)
    names = check_names(args.names)
    variants = None
    if args.variants is not None:
        variants = [x.strip() for x in args.variants.split(",") if x.strip()]
        if not variants:
            raise ValidationError("--variants: give at least one variant label")
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    out = Path(args.out)
    if args.report_only:
        if not out.is_dir():
            raise ValidationError(f"--out: {out} is not a folder of an experiment run")
    else:
        out = check_folder_output(out)
    with sigterm_as_interrupt():
        summary = run_experiments(
            names,
            profile(args.profile),
            out,
            jobs=args.jobs,
            scheduler=args.scheduler,
            seed=args.seed,
            progress=not args.json,
            log=(lambda s: None) if args.json else print,
            report_only=args.report_only,
            world_engine=args.world_engine,
            variants=variants,
        )
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(f"results in {args.out}/tables.md")
    return 0
