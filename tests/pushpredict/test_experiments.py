"""The experiment runner: the smoke profile of every experiment, resuming, and a Dask cluster."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pushpredict.experiments.runner import Cell, check_names, execute, plan_cells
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
    cells = plan_cells(exp, prof, paths, {}, tmp_path, 0)
    lwpr = [c for c in cells if c.variant.name == "LWPR-G"]
    assert len(lwpr) == prof.folds == 2 and len({c.group.name for c in lwpr if c.group}) == 1
    assert not any(c.group for c in cells if c.variant.name == "static")
    assert lwpr[0].group is not None
    pool = set(lwpr[0].group.pool[1])
    res = execute(cells, progress=False)
    for c, r in zip(cells, res, strict=True):
        train = set(c.train[0][1])
        assert r["error"] is None
        if c.group is not None:
            assert train == pool - set(c.group.members)
        assert r["n_train"] == len(train) and len(r["per_push"]) == len(c.test[0][1])
        assert all(math.isfinite(p["e_av_norm"]) for p in r["per_push"])
    assert {r["fold"] for r in res if r["predictor"] == "LWPR-G"} == {0, 1}


def test_every_group_is_a_whole_partition_of_its_pool(tmp_path: Path) -> None:
    """R1's folds have uneven training sizes; each LWPR group must still hold all folds of its pool."""
    prof = profile("quick")
    cells = plan_cells(build("R1", prof), prof, {}, {}, tmp_path, 0)
    groups: dict[str, list[Cell]] = {}
    for c in cells:
        if c.group is not None:
            groups.setdefault(c.group.name, []).append(c)
    assert len(groups) == 3 * 4  # three LWPR variants x four MIT objects
    for members in groups.values():
        pool = members[0].group.pool[1]  # type: ignore[union-attr]
        held = sorted(i for c in members for i in c.group.members)  # type: ignore[union-attr]
        assert held == sorted(pool)
        assert [c.fold for c in members] == list(range(len(members)))
    # the case that needs it: folds of one pool with different training sizes
    assert any(len({len(c.train[0][1]) for c in m}) > 1 for m in groups.values())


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
    assert a.model_file is not None and a.model_file == s1.model_file
    model_file = a.model_file
    assert not model_file.exists()
    run_cell(a)
    assert model_file.exists()
    stamp = model_file.stat().st_mtime_ns
    reused = run_cell(s1)
    assert model_file.stat().st_mtime_ns == stamp  # loaded, not refitted
    fresh = run_cell(replace(s1, model_file=None, cells_dir=tmp_path, stem="fresh"))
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
    cells = plan_cells(exp, prof, {}, {}, tmp_path, 0)
    assert len(cells) == len(shapes) * len(exp.variants)
    assert not any(c.group for c in cells)  # LWPR fits each held-out shape's model on its own
    for c in cells:
        ((path, train),) = c.train
        ((_p, test),) = c.test
        shape = c.held_out
        assert shapes[c.fold] == shape and path == str(SHIPPED_MIT)
        assert sorted(train) == [i for i, e in enumerate(eps) if e.object_id != shape]
        mine = [i for i, e in enumerate(eps) if e.object_id == shape]
        assert list(test) == mine[: prof.test_per_fold * prof.folds] and len(test) == min(len(mine), 10)
        assert c.size == len(train)
        if c.variant.label == "KDEF-GA quat LB+C":
            # no train_key on real data: the fit chooses its own bandwidths within the budget
            assert c.settings["bandwidths"] == "learned" and "bandwidth_scales" not in c.settings
            assert c.settings["selection_budget"] == prof.selection_budget
        # the MIT pusher (a 4.7 mm rod), not the rig's 15 mm finger the learners default to
        # (physics takes the radius from the pushes' params, tested in rig_sim)
        expected = None if c.variant.name in ("static", "physics") else 0.0047
        assert c.settings.get("finger_radius") == expected, c.variant
    assert len({c.out for c in cells}) == len(cells)
    r1 = plan_cells(build("R1", prof), prof, {}, {}, tmp_path, 0)
    # physics has no finger_radius setting: its replay takes the radius from the pushes' params (tested in rig_sim)
    assert {c.settings.get("finger_radius") for c in r1 if c.variant.name not in ("static", "physics")} == {0.0047}
    assert any(c.variant.name == "physics" for c in r1)
    # physics replays the real pushes in the MCube scene (rig_sim.mcube), and the hybrid's step engine
    # steps it, named in their cells (not the rig's scene of earlier runs)
    for c in [*cells, *r1]:
        engine = c.variant.name in ("physics", "HYBRID-KDEF-GA")
        assert c.settings.get("scene") == ("mcube" if engine else None), c.variant
    assert any(c.variant.name == "HYBRID-KDEF-GA" for c in r1)


# -- cells: ids kept from the task dicts of the old runner ----------------------------------------
def _legacy_cell_id(task: dict[str, Any]) -> str:
    """A cell's id as the runner computed it from its task dict, before :class:`Cell` existed."""
    text = json.dumps(
        {k: task[k] for k in ("experiment", "variant", "size", "fold", "settings", "train", "test")},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _legacy_task(c: Cell) -> dict[str, Any]:
    """The task dict the old runner planned for the cell ``c`` (variant as a list, pushes as lists)."""
    return {"experiment": c.experiment, "variant": c.variant.key(), "size": c.size, "fold": c.fold,
            "settings": c.settings, "train": [(p, list(i)) for p, i in c.train],
            "test": [(p, list(i)) for p, i in c.test]}


def test_cell_ids_are_those_of_the_old_task_dicts(tmp_path: Path) -> None:
    """The result files of a run started by the old runner (``cells/<stem>-<id>.json``) are found
    again: the ids below were computed by the old dict-based ``runner.cell_id`` for the same cells."""
    from pushpredict.experiments.cells import ref
    from pushpredict.experiments.spec import Variant

    learned = Cell(
        experiment="L2", variant=Variant("KDEF-GA", "quat", "learned"), size=4, fold=1,
        settings={"param": "quat", "m_max": 20, "bandwidths": "learned", "contact_constraint": True,
                  "selection_budget": 5.0, "bandwidth_scales": [1.0, 1.5]},
        train=(ref("cache/box.mcap", [0, 1, 2, 3]),), test=(ref("cache/box.mcap", [4]),), seed=1004,
        cells_dir=tmp_path, stem="L2-KDEF-GA_quat_LB+C-n4-f1",
    )
    physics = Cell(
        experiment="R1", variant=Variant("physics"), size=12, fold=0,
        settings={"grid": "smoke", "finger_radius": 0.0047},
        train=(ref("bags/mit.mcap", [1, 2, 5]),), test=(ref("bags/mit.mcap", [0]),), seed=12,
        cells_dir=tmp_path, stem="R1-physics-n12-f0", held_out="x",
    )
    assert learned.id == "2593ddf5ffa7b20a"
    assert physics.id == "794824f087ae6821"
    assert learned.out == tmp_path / "L2-KDEF-GA_quat_LB+C-n4-f1-2593ddf5ffa7b20a.json"
    # what is not part of the id does not change it
    assert replace(physics, seed=99, held_out=None, keep_prediction=True).id == physics.id
    assert replace(physics, settings={"grid": "quick", "finger_radius": 0.0047}).id != physics.id


def _fake_selection(exps: list[Any]) -> dict[str, Any]:
    sel: dict[str, Any] = {}
    for e in exps:
        for v in e.variants:
            if v.family == "kernel" and v.mode == "paper":
                sel[v.label] = {"H": 0.5}
            elif v.family == "lwpr":
                sel[v.label] = {"init_D": 0.1}
            if v.mode == "learned" and e.train_key:
                sel[f"{v.label}@{e.train_key}"] = [1.0, 1.5, 2.0]
    return sel


@pytest.mark.parametrize("name", ["L2", "A", "S2", "S3", "R1", "R2"])
def test_planned_cells_have_the_ids_and_files_of_the_old_task_dicts(name: str, tmp_path: Path) -> None:
    """Every cell the runner plans (smoke profile; nothing runs) has the id the old task dict of the
    same cell had, and its file is named as before (experiment, label, size, fold, id)."""
    from pushpredict.experiments.runner import dataset_path

    prof = profile("smoke")
    exp = build(name, prof)
    paths = {s: dataset_path(s, tmp_path / "cache") for s in (*exp.pool, *exp.train, *exp.test)}
    cells = plan_cells(exp, prof, paths, _fake_selection([exp]), tmp_path / "cells", 0)
    assert cells
    for c in cells:
        old_id = _legacy_cell_id(_legacy_task(c))
        label = c.variant.label.replace(" ", "_")
        assert c.id == old_id
        assert c.out == tmp_path / "cells" / f"{name}-{label}-n{c.size}-f{c.fold}-{old_id}.json"
    assert len({c.out for c in cells}) == len(cells)


def test_selection_cells_have_the_ids_of_the_old_task_dicts(tmp_path: Path) -> None:
    from pushpredict.experiments.selection import selection_cells, selection_grids
    from pushpredict.experiments.spec import generalisation_variants

    prof = profile("quick")
    variants = generalisation_variants()
    grids = selection_grids(variants, prof)
    # the paper's kernel variants choose H, the LWPR ones init_D; the LB+C ones and baselines nothing
    assert {lb: k for lb, (k, _g) in grids.items()} == {
        **{v.label: "H" for v in variants if v.name.startswith("KDE") and v.mode == "paper"},
        **{v.label: "init_D" for v in variants if v.name.startswith("LWPR")},
    }
    searched = [v for v in variants if v.label in grids]
    planned = selection_cells(searched, grids, prof, "cache/box.mcap", tmp_path, 0)
    assert len(planned) == sum(len(grids[v.label][1]) for v in searched)
    for label, key, value, c in planned:
        assert c.experiment == "select" and c.settings[key] == value and c.variant.label == label
        tag = "H" if key == "H" else "D"
        assert c.out.name == f"select-{label.replace(' ', '_')}-{tag}{value}-{_legacy_cell_id(_legacy_task(c))}.json"


# -- settings: each family gets what it accepts, typos are refused --------------------------------
@pytest.mark.parametrize("name", ["smoke", "quick", "full"])
def test_every_variant_gets_only_settings_its_predictor_has(name: str) -> None:
    from pushpredict.experiments.settings import make, variant_settings
    from pushpredict.experiments.spec import HYBRID_VARIANTS, generalisation_variants, table_variants

    prof = profile(name)
    for v in {*table_variants(), *generalisation_variants(), *HYBRID_VARIANTS}:
        sel = {f"{v.label}@box-forward": [1.0, 2.0, 3.0]}
        s = variant_settings(v, prof, sel, "box-forward")
        model = make(v, s)  # every setting given is one of the predictor's (make_predictor refuses others)
        got = model.get_settings()
        assert all(got[k] == val for k, val in s.items()), v.label
        family = v.family
        if family == "engine":
            assert s == prof.physics_settings
        elif family == "baseline":
            assert s == {}
        elif family == "lwpr":
            assert s == {"param": v.param, **prof.lwpr_settings}
        else:  # kernel and hybrid: the kernel settings; the hybrid also the engine's
            assert set(prof.kde_settings) <= set(s)
            if family == "hybrid":
                assert set(prof.physics_settings) <= set(s)
            else:
                assert "grid" not in s
            learned = family == "hybrid" or v.mode == "learned"
            assert s["bandwidths"] == ("learned" if learned else "rule-of-thumb")
            assert ("bandwidth_scales" in s) == learned


def test_make_refuses_a_setting_the_predictor_does_not_have() -> None:
    from pushpredict.experiments.settings import make
    from pushpredict.experiments.spec import Variant

    with pytest.raises(ValidationError, match=r"KDEF-GA: unknown setting\(s\) \['init_D'\]"):
        make(Variant("KDEF-GA", "quat"), {"param": "quat", "init_D": 0.1})
    with pytest.raises(ValidationError, match=r"physics: unknown setting\(s\) \['m_max'\]"):
        make(Variant("physics"), {"grid": "smoke", "m_max": 20})


def test_a_typo_in_a_profile_is_refused_when_the_profile_is_built() -> None:
    smoke = profile("smoke")
    with pytest.raises(ValidationError, match=r"profile smoke: kde_settings .*unknown setting 'm_maxx'"):
        replace(smoke, kde_settings={"m_maxx": 20})
    with pytest.raises(ValidationError, match=r"lwpr_settings .*unknown setting 'H' \(not a setting of LWPR-G"):
        replace(smoke, lwpr_settings={"H": 0.5})
    # the physics settings go to the hybrid too: one only the physics predictor has is refused
    with pytest.raises(ValidationError, match=r"physics_settings \(for the engine and hybrid predictors\): "
                                              r"unknown setting 'rate_hz' \(not a setting of HYBRID-KDEF-GA\)"):
        replace(smoke, physics_settings={"grid": "smoke", "rate_hz": 240.0})
    assert replace(smoke, lwpr_settings={"init_D": 0.1}).lwpr_settings == {"init_D": 0.1}


def test_settings_and_selection_follow_the_family_not_the_name(renamed_predictors: None) -> None:
    """A kernel learner and a hybrid whose names start with neither ``KDE`` nor ``HYBRID-``."""
    from pushpredict.experiments.report import info_level
    from pushpredict.experiments.selection import selection_grids
    from pushpredict.experiments.settings import make, variant_settings
    from pushpredict.experiments.spec import Variant

    prof = profile("quick")
    smooth, resid = Variant("SMOOTH-GA", "quat"), Variant("RESID-GA", "quat", "learned")
    assert (smooth.family, resid.family) == ("kernel", "hybrid")
    s = variant_settings(smooth, prof, {}, None)
    assert s == {"param": "quat", **prof.kde_settings, "bandwidths": "rule-of-thumb", "contact_constraint": False}
    h = variant_settings(resid, prof, {}, None)
    assert h == {"param": "quat", **prof.kde_settings, **prof.physics_settings, "bandwidths": "learned",
                 "contact_constraint": True, "selection_budget": prof.selection_budget}
    make(resid, h)
    assert selection_grids([smooth, resid], prof) == {"SMOOTH-GA quat": ("H", prof.h_grid)}
    assert info_level("SMOOTH-GA quat") == ("SMOOTH", "GA") and info_level("RESID-GA quat LB+C") is None
    assert info_level("KDEF-GAE vmf") == ("KDEF", "GAE") and info_level("physics") is None


def test_r1_results_carry_the_test_pushes_objects_and_a_per_shape_table(tmp_path: Path) -> None:
    """R1's cells are annotated with each test push's object id (from the shipped MIT bag), and the
    report's per-shape table averages each variant's pushes of each shape."""
    from pushpredict.experiments.report import per_shape_table
    from pushpredict.experiments.runner import SHIPPED_MIT, load, with_objects

    prof = profile("quick")
    cells = plan_cells(build("R1", prof), prof, {}, {}, tmp_path, 0)
    eps = load(SHIPPED_MIT)
    fake = [{"label": c.variant.label, "error": None,
             "per_push": [{"e_av_norm": 0.1 * (k + 1)} for k, _ in enumerate(i for _p, idx in c.test for i in idx)]}
            for c in cells]
    out = with_objects(cells, fake)
    for c, r in zip(cells, out, strict=True):
        want = [eps[i].object_id for _p, idx in c.test for i in idx]
        assert r["objects"] == want and len(want) == len(r["per_push"])
    # every cell of one object holds only that object's pushes (per-shape cross-validation)
    assert all(len(set(r["objects"])) == 1 for r in out)
    table = per_shape_table(out)
    shapes = sorted({e.object_id for e in eps})
    assert table.count("\n| ") == 1 + len({c.variant.label for c in cells})  # header + one row per variant
    header = next(line for line in table.splitlines() if line.startswith("| Predictor |"))
    assert header.split(" | ")[1:] == [*shapes[:-1], f"{shapes[-1]} |"]
    # the mean of one variant on one shape, computed directly
    lab, shape = cells[0].variant.label, out[0]["objects"][0]
    vals = [p["e_av_norm"] for r in out if r["label"] == lab for o, p in zip(r["objects"], r["per_push"], strict=True)
            if o == shape]
    row = next(line for line in table.splitlines() if line.startswith(f"| {lab} |"))
    assert f"{np.mean(vals):.3f}±" in row.split(" | ")[1 + shapes.index(shape)]
    assert per_shape_table([{**r, "objects": None} for r in out]) == ""  # simulated cells: no table


def test_bandwidth_fits_in_worker_processes_choose_what_one_process_chooses(tmp_path: Path) -> None:
    """learned_bandwidths with two workers returns the same multipliers, in the same order, as one
    process (the evaluation count bounds each selection; the time budget is set out of reach)."""
    from pushpredict.experiments.selection import learned_bandwidths
    from pushpredict.experiments.spec import LEARNED_VARIANTS

    prof = replace(profile("smoke"), selection_budget=600.0)
    exps = [build("L2", prof), build("L3", prof)]
    one = learned_bandwidths(LEARNED_VARIANTS, exps, prof, tmp_path, jobs=1, seed=0, progress=False)
    two = learned_bandwidths(LEARNED_VARIANTS, exps, prof, tmp_path, jobs=2, seed=0, progress=False)
    assert list(one) == list(two) == [f"KDEF-GA quat LB+C@{k}{s}" for k in ("box-forward", "cylinder-forward")
                                      for s in ("", ":selection")]
    assert json.dumps({k: v for k, v in one.items() if not k.endswith(":selection")}, sort_keys=True) == json.dumps(
        {k: v for k, v in two.items() if not k.endswith(":selection")}, sort_keys=True)
