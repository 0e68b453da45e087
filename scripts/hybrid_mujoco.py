"""L1-L3 on a MuJoCo reality at the largest `quick` training size only, for the hybrid (issue 19).

The same cells as ``pushpredict experiment L1 L2 L3 --profile quick --world-engine mujoco --variants
...`` (same datasets, folds, settings and model selection: the run folder's ``selection.json``,
which such a run writes first), but only at each experiment's largest training size (L1 70, L2 40,
L3 20 pushes), experiments in the order given; the report (tables.md, results.json with the
verdicts) is rewritten after each experiment.  Cells already in the folder are reused.

Run: nice -n 10 .venv/bin/python scripts/hybrid_mujoco.py --out out/hybrid-mujoco L2 L3 L1 \\
        --variants "physics,static,attached,KDEF-GA quat LB+C,HYBRID-KDEF-GA quat LB+C"
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from pushpredict.experiments import report
from pushpredict.experiments.runner import ensure_dataset, execute, only_variants, plan_cells
from pushpredict.experiments.spec import build, profile


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("names", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--variants", required=True)
    ap.add_argument("--engine", default="mujoco")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    prof = profile("quick")
    labels = [x.strip() for x in args.variants.split(",") if x.strip()]
    selection = json.loads((out / "selection.json").read_text())
    done, results = [], {}
    for name in args.names:
        e = only_variants(build(name, prof, args.seed, args.engine), labels)
        e = replace(e, sizes=e.sizes[-1:], pool=e.pool[-1:])
        paths = {s: ensure_dataset(s, out / "cache") for s in (*e.pool, *e.train, *e.test)}
        tasks = plan_cells(e, prof, paths, selection, out / "cells", args.seed)
        results[name] = execute(tasks, jobs=1, scheduler=None, progress=True, desc=name)
        done.append(e)
        manifest: dict[str, Any] = {"experiments": [x.name for x in done], "profile": asdict(prof),
                                    "seed": args.seed, "world_engine": args.engine, "selection": selection,
                                    "largest_size_only": True, "variants": labels, "versions": report.versions()}
        report.write_all(out / "largest", done, results, manifest)
        print(f"{name}: report in {out / 'largest'}/tables.md", flush=True)


if __name__ == "__main__":
    main()
