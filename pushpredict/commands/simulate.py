"""``pushpredict simulate``: generate a push dataset with the rig (rig_sim), in PyBullet or MuJoCo.

Writes the episodes (observed object poses with the world's tracker noise,
and the exact ones; optionally joint states and camera frames with their
CameraInfo) to a rosbag2 file via :mod:`pushpredict_data.bags`.  The result is
identical for any ``--jobs``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pushpredict_core.errors import ValidationError
from pushpredict_data.outputs import check_bag_output, sigterm_as_interrupt

OBJECTS = ("polyflap", "box", "cylinder", "double_cylinder")
KINDS = ("forward", "backward", "down")
#: Largest --pushes of one run (each push's seed is made up front; split bigger datasets into runs).
MAX_PUSHES = 100_000
MAX_JOBS = 256


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate random pushes with the PyBullet rig and write a bag",
        description="Simulate random pushes (paper Section IX-B protocol) and write them to a bag.",
    )
    p.add_argument("--object", required=True, help=f"object to push: {', '.join(OBJECTS)}")
    p.add_argument(
        "--kind", default="forward", help=f"push kind: {', '.join(KINDS)} (default forward)"
    )
    p.add_argument("--pushes", type=int, required=True, help=f"number of pushes (1..{MAX_PUSHES})")
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument(
        "--world",
        type=Path,
        default=None,
        help="world YAML merged over rig_sim/worlds/default.yaml",
    )
    p.add_argument(
        "--fold-angle-range",
        type=float,
        nargs=2,
        metavar=("A", "B"),
        default=None,
        help="polyflap fold angle uniform in [A, B] degrees per push (experiment S3)",
    )
    p.add_argument(
        "--engine",
        default="pybullet",
        help="physics engine of the world: pybullet (default) or mujoco (finger-only, no camera); "
        "recorded in each episode's params",
    )
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--arm", action="store_true", help="drive the finger with the Katana-like arm (slower)"
    )
    p.add_argument(
        "--with-images", action="store_true", help="render camera frames into the bag (slow)"
    )
    p.add_argument(
        "--ground-truth",
        action="store_true",
        help="observed object poses without tracker noise (the exact poses are always recorded too, "
        "on /pushpredict/object_pose_exact)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout (and no progress bar)")
    p.add_argument("--out", type=Path, required=True, help="output bag (.mcap file or bag folder)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig_sim.world import load_world  # no pybullet import: argument errors stay one line

    if args.object not in OBJECTS:
        raise ValidationError(
            f"--object '{args.object}' unknown (expected one of {', '.join(OBJECTS)})"
        )
    if args.kind not in KINDS:
        raise ValidationError(f"--kind '{args.kind}' unknown (expected one of {', '.join(KINDS)})")
    if not 0 < args.pushes <= MAX_PUSHES:
        raise ValidationError(f"--pushes must be positive, at most {MAX_PUSHES}, got {args.pushes}")
    if not 0 <= args.seed < 2**63:
        raise ValidationError(f"--seed must be in 0..2**63-1, got {args.seed}")
    if not 0 < args.jobs <= MAX_JOBS:
        raise ValidationError(f"--jobs must be positive, at most {MAX_JOBS}, got {args.jobs}")
    from rig_sim.mujoco_rig import check_engine  # imports no engine

    check_engine(args.engine)
    world = load_world(args.world)
    from pushpredict_data.bags import BagWriter
    from rig_sim.arm import JOINT_NAMES
    from rig_sim.dataset import PushOptions, check_options, check_request, iter_pushes
    fold = tuple(args.fold_angle_range) if args.fold_angle_range is not None else None
    check_request(args.object, args.kind, args.pushes, args.jobs, world, fold)  # type: ignore[arg-type]
    out = check_bag_output(args.out, [args.world] if args.world is not None else [])
    opts = PushOptions(
        arm=args.arm,
        with_images=args.with_images,
        ground_truth=args.ground_truth,
        fold_angle_range=fold,  # type: ignore[arg-type]
        engine=args.engine,
    )
    check_options(opts)
    results: Any = iter_pushes(
        args.object, args.kind, args.pushes, args.seed, world, args.jobs, opts
    )
    if not (args.no_progress or args.json):
        from tqdm import tqdm

        results = tqdm(
            results, total=args.pushes, desc=f"simulate {args.object}/{args.kind}", unit="push"
        )
    n = 0
    with sigterm_as_interrupt(), BagWriter(out) as writer:
        for res in results:
            ep = res.episode
            shift = writer.write_episode(ep)
            if res.joints.shape[1] == len(JOINT_NAMES):
                for t, q in zip(ep.stamps, res.joints, strict=True):
                    writer.write_joint_state(float(t) + shift, JOINT_NAMES, q)
            if res.images and res.camera_k is not None:
                w, h = res.camera_size
                for t, rgb in res.images:
                    writer.write_camera_info(float(t) + shift, res.camera_k, w, h)
                    writer.write_image(float(t) + shift, rgb)
            n += 1
    noise = "none" if args.ground_truth else world.noise.model
    if args.json:
        summary = {"out": str(args.out), "episodes": n, "object": args.object, "kind": args.kind,
                   "engine": args.engine, "noise_model": noise, "seed": args.seed}
        print(json.dumps(summary))
    else:
        print(f"wrote {n} episodes to {args.out} (observed poses with noise model '{noise}', exact poses beside them)")
    return 0
