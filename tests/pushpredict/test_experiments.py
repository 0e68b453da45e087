"""The experiment runner: the smoke profile of every experiment, resuming, and a Dask cluster."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from pushpredict.experiments.runner import check_names, execute, plan_cells
from pushpredict.experiments.spec import build, profile
from pushpredict_core.errors import ValidationError


@pytest.fixture(scope="module")
def smoke_all(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exp")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pushpredict.cli",
            "experiment",
            "all",
            "--profile",
            "smoke",
            "--out",
            str(out),
            "--jobs",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=1200,  # every experiment, R2 included; several minutes on a busy machine
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_every_table_cell_is_finite(smoke_all: Path) -> None:
    res = json.loads((smoke_all / "results.json").read_text())["summary"]
    prof = profile("smoke")
    mit_shapes = ["ellip1", "ellip3", "hex", "rect1"]
    for name in ("L1", "L2", "L3", "A", "S1", "S2", "S3", "R1", "R2"):
        exp = build(name, prof)
        # R2: a row per held-out shape and variant, then one pooled over the shapes
        held: list[str | None] = [*mit_shapes, "all"] if name == "R2" else [None]
        assert sorted({r.get("held_out") for r in res[name]}, key=held.index) == held, name
        for shape in held:
            rows = {r["label"]: r for r in res[name] if r.get("held_out") == shape}
            for v in exp.variants:
                row = rows[v.label]
                assert row["failed_cells"] == 0, (name, v.label, row["errors"])
                for m in ("E_av_norm", "E_f_norm", "E_av", "E_f"):
                    assert math.isfinite(row[m]), (name, v.label, m)
                # simulated data is scored against its exact poses, the MIT pushes against the observed ones
                assert row["ground_truth"] == ("observed" if exp.real else "exact"), (name, v.label)
                if v.name == "static":
                    # static predicts the observed B_0: E_t <= R_t + |observed B_0 - exact B_0| (under 1 mm),
                    # divided by max(R_t, r_min = 1 cm)
                    assert row["E_av_norm"] <= 1.0 + (0.0 if exp.real else 0.1)
                if name == "R2" and shape != "all":
                    # smoke: at most test_per_fold * folds = 2 pushes of the shape, the other shapes' all
                    assert row["pushes"] == 2 and row["size"] == 50 - {"ellip1": 13, "ellip3": 10, "hex": 14,
                                                                      "rect1": 13}[shape]
    for f in ("results.csv", "manifest.json", "selection.json"):
        assert (smoke_all / f).exists()
    assert (smoke_all / "plots" / "L1_E_av_norm.png").exists()
    assert (smoke_all / "filmstrips" / "A.png").exists()
    tables = (smoke_all / "tables.md").read_text()
    assert "Ground truth: exact object poses" in tables
    r2 = tables[tables.index("## R2"):]
    for shape in mit_shapes:
        assert f"**held out: {shape}** (trained on the other shapes'" in r2
    assert "| KDEF-GA quat LB+C | " in r2 and "(real data, R2) learning predicts real pushes of a shape" in tables
    verdict = json.loads((smoke_all / "results.json").read_text())["verdicts"]["R2"]
    assert verdict["shapes"] == 4 and 0 <= verdict["wins"] <= 4


def test_resume_skips_finished_cells(smoke_all: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in (smoke_all / "cells").glob("*.json")}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pushpredict.cli",
            "experiment",
            "L2",
            "--profile",
            "smoke",
            "--out",
            str(smoke_all),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    after = {p: p.stat().st_mtime_ns for p in (smoke_all / "cells").glob("*.json")}
    assert before == after


def test_dask_cluster(tmp_path: Path, smoke_all: Path) -> None:
    """The same cells run on a local Dask cluster started here give the same numbers."""
    from dask.distributed import LocalCluster

    from pushpredict.experiments.spec import DataSpec

    prof = profile("smoke")
    exp = build("L2", prof)
    exp = type(exp)(
        exp.name,
        exp.title,
        tuple(v for v in exp.variants if v.name in ("static", "attached")),
        sizes=exp.sizes,
        pool=exp.pool,
    )
    cache = smoke_all / "cache"
    paths: dict[DataSpec, Path] = {s: cache / f"{s.key()}.mcap" for s in exp.pool}
    local = plan_cells(exp, prof, paths, {}, tmp_path / "a", 0)
    remote = plan_cells(exp, prof, paths, {}, tmp_path / "b", 0)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    res_local = execute(local, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        res_remote = execute(remote, scheduler=cluster.scheduler_address, progress=False)
    for a, b in zip(res_local, res_remote, strict=True):
        assert a["per_push"] == b["per_push"]


def test_bad_names_and_profiles() -> None:
    with pytest.raises(ValidationError, match="unknown experiment 'L9'"):
        check_names(["L9"])
    assert check_names(["all"])[:3] == ["L1", "L2", "L3"]
    with pytest.raises(ValidationError, match="unknown profile"):
        profile("huge")


def test_variants_subset_and_unknown_labels(tmp_path: Path) -> None:
    from pushpredict.experiments.runner import only_variants

    exp = build("L2", profile("smoke"))
    sub = only_variants(exp, ["physics", "HYBRID-KDEF-GA quat LB+C"])
    assert [v.label for v in sub.variants] == ["physics", "HYBRID-KDEF-GA quat LB+C"]
    assert only_variants(exp, None) is exp
    r = subprocess.run([sys.executable, "-m", "pushpredict.cli", "experiment", "L2", "--profile", "smoke", "--out",
                        str(tmp_path / "run"), "--variants", "physics,KDEF-Z quat"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.strip().splitlines() if "pybullet build time" not in ln]
    assert len(err) == 1 and "has no variant ['KDEF-Z quat']" in err[0]


def test_lwpr_folds_run_as_one_tree(tmp_path: Path, smoke_all: Path) -> None:
    """The folds of an LWPR variant form one group, trained by tree cross-validation; each
    fold's model trains on exactly the other folds."""
    from pushpredict.experiments.spec import DataSpec

    prof = profile("smoke")
    exp = build("L2", prof)
    exp = type(exp)(exp.name, exp.title, tuple(v for v in exp.variants if v.label in ("LWPR-G euler", "static")),
                    sizes=exp.sizes, pool=exp.pool)
    paths: dict[DataSpec, Path] = {s: smoke_all / "cache" / f"{s.key()}.mcap" for s in exp.pool}
    tasks = plan_cells(exp, prof, paths, {}, tmp_path, 0)
    lwpr = [t for t in tasks if t["variant"][0] == "LWPR-G"]
    assert len(lwpr) == prof.folds == 2 and len({t["group"] for t in lwpr}) == 1
    assert not any("group" in t for t in tasks if t["variant"][0] == "static")
    pool = set(lwpr[0]["pool"][1])
    res = execute(tasks, progress=False)
    for t, r in zip(tasks, res, strict=True):
        train = set(t["train"][0][1])
        assert r["error"] is None
        if "group" in t:
            assert train == pool - set(t["fold_members"])
        assert r["n_train"] == len(train) and len(r["per_push"]) == len(t["test"][0][1])
        assert all(math.isfinite(p["e_av_norm"]) for p in r["per_push"])
    assert {r["fold"] for r in res if r["predictor"] == "LWPR-G"} == {0, 1}


def test_every_group_is_a_whole_partition_of_its_pool(tmp_path: Path) -> None:
    """R1's folds have uneven training sizes; each LWPR group must still hold all folds of its pool."""
    prof = profile("quick")
    tasks = plan_cells(build("R1", prof), prof, {}, {}, tmp_path, 0)
    groups: dict[str, list[dict]] = {}
    for t in tasks:
        if "group" in t:
            groups.setdefault(t["group"], []).append(t)
    assert len(groups) == 3 * 4  # three LWPR variants x four MIT objects
    for members in groups.values():
        pool = members[0]["pool"][1]
        held = sorted(i for t in members for i in t["fold_members"])
        assert held == sorted(pool)
        assert [t["fold"] for t in members] == list(range(len(members)))
    # the case that needs it: folds of one pool with different training sizes
    assert any(len({len(t["train"][0][1]) for t in m}) > 1 for m in groups.values())


def test_a_and_s1_share_their_lwpr_fits(tmp_path: Path, smoke_all: Path) -> None:
    """A and S1 train on the same pushes: S1's LWPR cell loads A's fitted model (a model file, no
    pickle) and scores exactly as a fresh fit."""
    from pushpredict.experiments.runner import run_cell
    from pushpredict.experiments.spec import DataSpec

    prof = profile("smoke")
    plans = {}
    for name in ("A", "S1"):
        exp = build(name, prof)
        exp = type(exp)(exp.name, exp.title, tuple(v for v in exp.variants if v.label == "LWPR-G euler"),
                        train=exp.train, test=exp.test)
        paths: dict[DataSpec, Path] = {s: smoke_all / "cache" / f"{s.key()}.mcap" for s in (*exp.train, *exp.test)}
        (tmp_path / name).mkdir()
        (plans[name],) = plan_cells(exp, prof, paths, {}, tmp_path / name, 0)
    a, s1 = plans["A"], plans["S1"]
    assert a["model_file"] == s1["model_file"]
    model_file = Path(a["model_file"])
    assert not model_file.exists()
    run_cell(a)
    assert model_file.exists()
    stamp = model_file.stat().st_mtime_ns
    reused = run_cell(s1)
    assert model_file.stat().st_mtime_ns == stamp  # loaded, not refitted
    fresh_task = {k: v for k, v in s1.items() if k != "model_file"}
    fresh_task["out"] = str(tmp_path / "fresh.json")
    fresh = run_cell(fresh_task)
    assert reused["error"] is None and reused["per_push"] == fresh["per_push"]


def test_report_only_reports_finished_experiments_and_computes_nothing(tmp_path: Path, smoke_all: Path) -> None:
    run_dir = smoke_all  # cell ids name the run's dataset paths, so the run is reported in place
    l3 = sorted((run_dir / "cells").glob("L3-*.json"))[0]
    aside = tmp_path / l3.name
    saved = {f: (run_dir / f).read_bytes() for f in ("results.json", "tables.md", "manifest.json", "results.csv")}
    l3.rename(aside)  # L3 unfinished
    try:
        n_cells = len(list((run_dir / "cells").glob("*.json")))
        r = subprocess.run(
            [sys.executable, "-m", "pushpredict.cli", "experiment", "L2", "L3", "--profile", "smoke", "--out",
             str(run_dir), "--report-only"],
            capture_output=True, text=True, timeout=300,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        assert "L3: 1 of" in r.stdout and "left out" in r.stdout
        assert len(list((run_dir / "cells").glob("*.json"))) == n_cells  # nothing computed
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert manifest["experiments"] == ["L2"] and manifest["unfinished"] == ["L3"] and manifest["report_only"]
        ran = json.loads(saved["manifest.json"])
        assert manifest["wall_s"] == ran["wall_s"] and manifest["jobs"] == ran["jobs"]  # the run's own facts kept
        tables = (run_dir / "tables.md").read_text()
        assert "## L2" in tables and "## L3" not in tables
    finally:
        aside.rename(l3)
        for f, data in saved.items():  # the module's other tests read the full smoke report
            (run_dir / f).write_bytes(data)
    empty = tmp_path / "empty"
    empty.mkdir()
    r = subprocess.run(
        [sys.executable, "-m", "pushpredict.cli", "experiment", "L2", "--profile", "smoke", "--out", str(empty),
         "--report-only"],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 2 and "selection.json is missing" in r.stderr


def test_leave_one_shape_out_trains_on_the_other_shapes(tmp_path: Path) -> None:
    """R2: per MIT shape, every variant's one cell trains on all pushes of the other shapes and
    tests on (at most test_per_fold * folds of) that shape's pushes."""
    from pushpredict.experiments.runner import SHIPPED_MIT, load

    prof = profile("quick")
    exp = build("R2", prof)
    assert exp.real and exp.leave_one_shape_out and {"physics", "HYBRID-KDEF-GA"} <= {v.name for v in exp.variants}
    assert "KDEF-GA quat LB+C" in {v.label for v in exp.variants}
    eps = load(SHIPPED_MIT)
    shapes = sorted({e.object_id for e in eps})
    tasks = plan_cells(exp, prof, {}, {}, tmp_path, 0)
    assert len(tasks) == len(shapes) * len(exp.variants)
    assert not any("group" in t for t in tasks)  # LWPR fits each held-out shape's model on its own
    for t in tasks:
        ((path, train),) = t["train"]
        ((_p, test),) = t["test"]
        shape = t["held_out"]
        assert shapes[t["fold"]] == shape and path == str(SHIPPED_MIT)
        assert sorted(train) == [i for i, e in enumerate(eps) if e.object_id != shape]
        mine = [i for i, e in enumerate(eps) if e.object_id == shape]
        assert test == mine[: prof.test_per_fold * prof.folds] and len(test) == min(len(mine), 10)
        assert t["size"] == len(train)
        if t["variant"][0] == "KDEF-GA" and t["variant"][2:] == ["learned"]:
            # no train_key on real data: the fit chooses its own bandwidths within the budget
            assert t["settings"]["bandwidths"] == "learned" and "bandwidth_scales" not in t["settings"]
            assert t["settings"]["selection_budget"] == prof.selection_budget
        # the MIT pusher (a 4.7 mm rod), not the rig's 15 mm finger the learners default to
        # (physics takes the radius from the pushes' params, tested in rig_sim)
        expected = None if t["variant"][0] in ("static", "physics") else 0.0047
        assert t["settings"].get("finger_radius") == expected, t["variant"]
    assert len({t["out"] for t in tasks}) == len(tasks)
    r1 = plan_cells(build("R1", prof), prof, {}, {}, tmp_path, 0)
    # physics has no finger_radius setting: its replay takes the radius from the pushes' params (tested in rig_sim)
    assert {t["settings"].get("finger_radius") for t in r1 if t["variant"][0] not in ("static", "physics")} == {0.0047}
    assert any(t["variant"][0] == "physics" for t in r1)
