"""``pushpredict bag info``: summarise a dataset."""

from __future__ import annotations

import argparse
import json
from typing import Any

from pushpredict_data.bags import bag_info


def register(sub: Any) -> None:
    p = sub.add_parser("bag", help="inspect pushpredict bags", description="Inspect pushpredict bags.")
    bsub = p.add_subparsers(dest="bag_command", metavar="ACTION", parser_class=type(p))
    bsub.required = True
    info = bsub.add_parser("info", help="episodes, objects, steps, rates and duration of a bag")
    info.add_argument("bag", help="bag (.mcap file or rosbag2 folder)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    info = bag_info(args.bag)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"bag:       {info['path']}")
    print(f"episodes:  {info['episodes']}")
    print("objects:   " + ", ".join(f"{k} ({v})" for k, v in sorted(info["objects"].items())))
    print("kinds:     " + ", ".join(f"{k} ({v})" for k, v in sorted(info["kinds"].items())))
    print(f"exact:     {info['exact_poses']} of {info['episodes']} episodes have exact object poses")
    print("sources:   " + ", ".join(f"{k} ({v})" for k, v in sorted(info["sources"].items())))
    if info["engines"]:
        print("engines:   " + ", ".join(f"{k} ({v})" for k, v in sorted(info["engines"].items())))
    st, rt = info["steps"], info["rate_hz"]
    print(f"steps:     {st['total']} total, {st['min']}..{st['max']} per episode (median {st['median']:g})")
    print(f"rate:      {rt['median']:.2f} Hz (min {rt['min']:.2f}, max {rt['max']:.2f})")
    print(f"duration:  {info['duration_s']:.1f} s in the bag, {info['episode_duration_s']['total']:.1f} s of pushes")
    print("topics:")
    for name, t in sorted(info["topics"].items()):
        print(f"  {name:33s} {t['type']:34s} {t['messages']}")
    return 0
