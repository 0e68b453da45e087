"""``pushpredict evaluate-tracker``: accuracy and speed of the pose tracker on rig-rendered frames.

Renders simulated pushes with the PyBullet rig (rig_sim), tracks every frame with
:class:`pushpredict_ros.tracking.PoseTracker` and prints median / 95th percentile
position (mm) and rotation (deg) errors against the simulator, loss and
re-acquisition counts (including a scripted leave-view / occlusion sequence) and
the tracker's frames per second (rendering excluded).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import RECORD_HZ

OBJECTS = ("polyflap", "box", "cylinder", "double_cylinder")
KINDS = ("forward", "backward", "down")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate-tracker", help="measure the monocular pose tracker on frames rendered by the rig",
        description="Render simulated pushes, track them and print pose errors, losses and fps.",
    )
    p.add_argument("--object", required=True, help=f"object: {', '.join(OBJECTS)}")
    p.add_argument("--pushes", type=int, default=1, help="number of pushes (> 0, default 1)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument("--kind", default="forward", help=f"push kind: {', '.join(KINDS)} (default forward)")
    p.add_argument("--width", type=int, default=640, help="image width, pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height, pixels (default 480)")
    p.add_argument("--rate", type=float, default=RECORD_HZ,
                   help="camera frame rate, Hz; must divide 240 (default 15: one frame per record instant)")
    p.add_argument("--refinement", default="edges", help="corner refinement: edges (default) or subpix")
    p.add_argument("--no-scripted", action="store_true", help="skip the scripted leave-view / occlusion case")
    p.add_argument("--jobs", type=int, default=1, help="rendering processes (default 1)")
    p.add_argument("--json", action="store_true", help="print the full result as JSON")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> None:
    if args.object not in OBJECTS:
        raise ValidationError(f"--object '{args.object}' unknown (expected one of {', '.join(OBJECTS)})")
    if args.kind not in KINDS:
        raise ValidationError(f"--kind '{args.kind}' unknown (expected one of {', '.join(KINDS)})")
    if args.pushes <= 0:
        raise ValidationError(f"--pushes must be positive, got {args.pushes}")
    if not (64 <= args.width <= 4096 and 64 <= args.height <= 4096):
        raise ValidationError(f"--width/--height must be in 64..4096 pixels, got {args.width}x{args.height}")
    if not (math.isfinite(args.rate) and 0 < args.rate <= 240):
        raise ValidationError(f"--rate must be in (0, 240] Hz, got {args.rate}")
    if args.refinement not in ("edges", "subpix"):
        raise ValidationError(f"--refinement '{args.refinement}' unknown (expected edges or subpix)")
    if args.jobs <= 0:
        raise ValidationError(f"--jobs must be positive, got {args.jobs}")


def _line(name: str, s: dict[str, Any], unit: str) -> str:
    return f"{name} median {s['median']:.3f} {unit}, p95 {s['p95']:.3f} {unit}, max {s['max']:.3f} {unit} (n={s['n']})"


def run(args: argparse.Namespace) -> int:
    _check(args)
    from pushpredict_ros.tracking.evaluate import evaluate_on_rig

    res = evaluate_on_rig(args.object, args.pushes, args.seed, width=args.width, height=args.height,
                          rate_hz=args.rate, kind=args.kind, scripted=not args.no_scripted, jobs=args.jobs,
                          tracker_settings={"corner_refinement": args.refinement})
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"tracker on rig_sim '{args.object}': {args.pushes} push(es), seed {args.seed}, "
          f"{args.width}x{args.height} at {args.rate:g} Hz, {res['frames']} frames "
          f"({res['frames_with_pose']} with pose)")
    print("  " + _line("position error", res["position_mm"], "mm"))
    print("  " + _line("rotation error", res["rotation_deg"], "deg"))
    print(f"  losses {res['losses']}, re-acquisitions {res['reacquisitions']}")
    print(f"  tracker {res['tracker_fps']:.0f} fps (median {res['tracker_ms']['median']:.2f} ms, "
          f"p95 {res['tracker_ms']['p95']:.2f} ms per frame; rendering "
          f"{res['render_s_per_frame']:.3f} s per frame, excluded)")
    sc = res.get("scripted")
    if sc:
        print(f"  scripted leave-view/occlusion: loss detected {sc['loss_detected']}, re-acquired within "
              f"{sc['reacquired_within']} frame(s) of returning; losses {sc['losses']}, "
              f"re-acquisitions {sc['reacquisitions']}")
        print("    " + _line("position error", sc["position_mm"], "mm"))
    return 0
