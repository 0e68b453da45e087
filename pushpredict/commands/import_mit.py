"""``pushpredict import-mit``: convert the MIT MCube push sample to a bag."""

from __future__ import annotations

import argparse
import json
from typing import Any

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import RECORD_HZ
from pushpredict_data.bags import write_episodes
from pushpredict_data.mit_import import import_folder
from pushpredict_data.outputs import check_bag_output


def register(sub: Any) -> None:
    p = sub.add_parser(
        "import-mit",
        help="convert MIT MCube push h5 files to a pushpredict bag",
        description="Convert a folder of MIT MCube push h5 files (planar x, y, yaw) into push episodes "
        "in a rosbag2 dataset.",
    )
    p.add_argument("src", help="folder of .h5 files, e.g. ../shared/data/mit-push/abs/train")
    p.add_argument("--out", required=True, help="output bag (.mcap file, or a folder for a rosbag2 directory)")
    p.add_argument("--rate", type=float, default=RECORD_HZ,
                   help=f"resampling rate in Hz (default {RECORD_HZ:g}, as in the paper)")
    p.add_argument("--meshes", default=None, help="folder of object OBJ meshes (default: SRC/../../obj)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not 0 < args.rate <= 1000:  # also NaN
        raise ValidationError(f"--rate must be in (0, 1000] Hz, got {args.rate}")
    check_bag_output(args.out, [args.src])  # before the work: never replaces the input
    eps = import_folder(args.src, mesh_dir=args.meshes, rate_hz=args.rate, progress=not args.json)
    n = write_episodes(args.out, eps)
    objects: dict[str, int] = {}
    for e in eps:
        objects[e.object_id] = objects.get(e.object_id, 0) + 1
    if args.json:
        print(json.dumps({"out": args.out, "episodes": n, "objects": objects}))
    else:
        print(f"wrote {n} episodes of {len(objects)} objects to {args.out}")
    return 0
