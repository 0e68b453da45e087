"""Experiments on a MuJoCo reality: ``pushpredict experiment --world-engine mujoco``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from pushpredict.experiments.spec import DataSpec, build, profile
from pushpredict_data.bags import bag_info


@pytest.fixture(scope="module")
def smoke_mj(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exp-mj")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pushpredict.cli",
            "experiment",
            "L3",
            "S2",
            "--profile",
            "smoke",
            "--world-engine",
            "mujoco",
            "--out",
            str(out),
            "--jobs",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_cache_keys_name_the_engine_and_pybullet_keys_are_unchanged() -> None:
    pb = DataSpec("box", "forward", 10, 3)
    mj = DataSpec("box", "forward", 10, 3, engine="mujoco")
    assert pb.key() != mj.key() and mj.key().startswith("mujoco-box-forward-10-s3-")
    assert pb.key().startswith("box-forward-10-s3-")
    prof = profile("smoke")
    for name in ("L1", "A", "S2", "S3"):
        specs = [*build(name, prof, 0, "mujoco").pool, *build(name, prof, 0, "mujoco").train]
        assert specs and all(s.engine == "mujoco" for s in specs)
        assert all(s.engine == "pybullet" for s in build(name, prof).pool + build(name, prof).train)


def test_smoke_runs_end_to_end_on_mujoco_data(smoke_mj: Path) -> None:
    res = json.loads((smoke_mj / "results.json").read_text())
    assert res["manifest"]["world_engine"] == "mujoco"
    prof = profile("smoke")
    for name in ("L3", "S2"):
        rows = {r["label"]: r for r in res["summary"][name]}
        for v in build(name, prof).variants:
            assert rows[v.label]["failed_cells"] == 0, (name, v.label, rows[v.label]["errors"])
            assert math.isfinite(rows[v.label]["E_av_norm"]), (name, v.label)
        assert "physics" in rows  # the PyBullet baseline, tuned on the MuJoCo training pushes
    bags = sorted((smoke_mj / "cache").glob("*.mcap"))
    assert bags and all(b.name.startswith("mujoco-") for b in bags)
    for b in bags:
        info = bag_info(b)
        assert info["engines"] == {"mujoco": info["episodes"]}
    assert "simulated world: mujoco" in (smoke_mj / "tables.md").read_text()


def test_a_run_folder_keeps_its_world_engine(smoke_mj: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pushpredict.cli", "experiment", "L2", "--profile", "smoke", "--out", str(smoke_mj)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "holds a run on the mujoco world" in err[-1]


def test_bad_world_engine_exits_2_with_one_line(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pushpredict.cli",
            "experiment",
            "L2",
            "--profile",
            "smoke",
            "--world-engine",
            "ode",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    err = [ln for ln in r.stderr.strip().splitlines() if "pybullet build time" not in ln]
    assert r.returncode == 2 and len(err) == 1 and "engine 'ode' unknown" in err[0]
    assert not (tmp_path / "x").exists()
