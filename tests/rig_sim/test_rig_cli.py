"""``pushpredict simulate`` end to end and its error exits."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pushpredict.cli import main
from pushpredict_data.bags import read_episodes


def test_simulate_writes_a_bag(tmp_path, capsys):
    out = tmp_path / "box.mcap"
    rc = main(
        [
            "simulate",
            "--object",
            "box",
            "--pushes",
            "2",
            "--seed",
            "1",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    eps = read_episodes(out)
    assert len(eps) == 2 and all(e.n_steps == 150 and e.object_id == "box" for e in eps)
    assert "wrote 2 episodes" in capsys.readouterr().out
    # observed poses (tracker noise, under 3 mm) and exact poses side by side
    for e in eps:
        assert e.ground_truth == "exact" and e.params["noise_model"] == "tracker"
        d = abs(e.object_pos - e.object_pos_exact)
        assert 0.0 < d.max() < 0.003


def test_bad_noise_world_exits_2_with_one_line(tmp_path, capsys):
    w = tmp_path / "w.yaml"
    w.write_text("noise: {position_std: 0.002}\n")  # an old world file, without model: independent
    rc = main(["simulate", "--object", "box", "--pushes", "1", "--world", str(w), "--out", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "noise.position_std applies to noise.model 'independent' only" in err[0]
    assert not (tmp_path / "x.mcap").exists()


def test_simulate_arm_writes_joint_states(tmp_path):
    from rosbags.highlevel import AnyReader

    out = tmp_path / "arm.mcap"
    assert (
        main(
            [
                "simulate",
                "--object",
                "cylinder",
                "--pushes",
                "1",
                "--arm",
                "--no-progress",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    with AnyReader([out]) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    assert counts["/joint_states"] == 151


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--object", "teapot", "--pushes", "1"], "--object 'teapot' unknown"),
        (["--object", "box", "--pushes", "0"], "--pushes must be positive"),
        (["--object", "box", "--pushes", "1", "--kind", "up"], "--kind 'up' unknown"),
        (["--object", "box", "--pushes", "1", "--jobs", "0"], "--jobs must be positive"),
        (["--object", "box", "--pushes", "1", "--world", "/nonexistent/w.yaml"], "cannot read"),
        (["--object", "box", "--pushes", "1", "--fold-angle-range", "60", "120"], "polyflap only"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, match):
    rc = main(["simulate", *args, "--out", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0]
    assert not (tmp_path / "x.mcap").exists()


def test_negative_friction_world_exits_2(tmp_path, capsys):
    w = tmp_path / "w.yaml"
    w.write_text("objects:\n  box:\n    physics: {lateral_friction: -1}\n")
    rc = main(
        [
            "simulate",
            "--object",
            "box",
            "--pushes",
            "1",
            "--world",
            str(w),
            "--out",
            str(tmp_path / "x.mcap"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "lateral_friction must be >= 0" in err


def _cli(*args: str, cwd) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pushpredict.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_simulate_json_stdout_is_json_and_the_engine_banner_stays_off_it(tmp_path):
    """PyBullet's C-level chatter (``pybullet build time``) never reaches stdout: ``--json``
    output parses as it is; the banner, if any, is on stderr."""
    out = tmp_path / "box.mcap"
    r = _cli("simulate", "--object", "box", "--pushes", "1", "--json", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 1 and summary["out"] == str(out) and summary["noise_model"] == "tracker"
    assert "build time" not in r.stdout and "argv[0]" not in r.stdout
    assert len(read_episodes(out)) == 1


def test_commands_without_the_simulator_print_no_engine_banner(tmp_path):
    """Building the parser registers the physics predictor, which must not start PyBullet."""
    r = _cli("train", "--help", cwd=tmp_path)
    assert r.returncode == 0 and "--predictor" in r.stdout
    assert "build time" not in r.stdout + r.stderr
