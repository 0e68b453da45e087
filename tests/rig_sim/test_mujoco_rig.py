"""The MuJoCo world engine (rig_sim.mujoco_rig): physics, determinism, bag metadata, CLI errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rig_sim_helpers import line_push
from scipy.spatial.transform import Rotation

from pushpredict.cli import main
from pushpredict_core.errors import ValidationError
from pushpredict_data.bags import bag_info, read_episodes
from rig_sim.dataset import PushOptions, simulate_push, simulate_pushes
from rig_sim.mujoco_rig import MujocoConfig, MujocoRig, check_engine
from rig_sim.objects import mass_properties, resting_height
from rig_sim.scene import Recording
from rig_sim.world import WorldConfig

R_TIP = 0.015


def run_line_mj(world: WorldConfig, object_id: str, push, *, xy=(0.4, 0.0)) -> Recording:
    cfg = world.object(object_id)
    with MujocoRig(cfg.shape, cfg.physics, world=world) as rig:
        rig.place_object([xy[0], xy[1], resting_height(cfg.shape) + 0.001], [0, 0, 0, 1])
        rig.settle()
        return rig.run_push(push)


def _yaw_and_tilt(quat0: np.ndarray, quat1: np.ndarray) -> tuple[float, float]:
    rel = Rotation.from_quat(quat1) * Rotation.from_quat(quat0).inv()
    z = Rotation.from_quat(quat1).apply([0, 0, 1])
    return float(np.degrees(rel.as_euler("ZYX")[0])), float(np.degrees(np.arccos(np.clip(z[2], -1, 1))))


def _check_trial(rec: Recording) -> None:
    assert rec.stamps.shape == (151,)  # 150 steps at 15 Hz over 10 s
    assert rec.object_pos.shape == (151, 3) and rec.object_quat.shape == (151, 4)
    assert rec.penetration.max() < 0.003  # finger never sinks into the object by more than 3 mm
    assert np.linalg.norm(rec.finger_pos - rec.commanded, axis=1).max() < 0.002  # the servo tracks the line


def test_scene_has_the_true_inertia_and_com_offset(world):
    cfg = world.object("polyflap")
    mp = mass_properties(cfg.shape, cfg.physics.mass, cfg.physics.com_offset)
    with MujocoRig(cfg.shape, cfg.physics, world=world) as rig:
        body = rig._obj_body
        assert rig.model.body_mass[body] == pytest.approx(cfg.physics.mass)
        np.testing.assert_allclose(rig.model.body_ipos[body], mp.com, atol=1e-12)
        np.testing.assert_allclose(np.sort(rig.model.body_inertia[body]), np.sort(mp.principal_moments), rtol=1e-9)
        assert rig.model.opt.cone == 1  # elliptic
        assert rig.dt == pytest.approx(1.0 / 480.0) and rig.model.opt.noslip_iterations == 2


def test_box_low_central_push_slides(world):
    rec = run_line_mj(world, "box", line_push((0.35 - R_TIP - 0.03, 0.0, 0.04), (1, 0, 0), 0.25))
    _check_trial(rec)
    moved = rec.object_pos[-1, 0] - rec.object_pos[0, 0]
    yaw, tilt = _yaw_and_tilt(rec.object_quat[0], rec.object_quat[-1])
    assert 0.19 < moved < 0.23  # 25 cm push minus the 3 cm approach
    assert abs(yaw) < 15.0 and tilt < 3.0  # the 3 mm COM offset turns it a little
    assert rec.object_pos[:, 2].max() - rec.object_pos[0, 2] < 0.003


def test_box_high_push_topples(world):
    rec = run_line_mj(world, "box", line_push((0.35 - R_TIP - 0.03, 0.0, 0.13), (1, 0, 0), 0.25))
    _check_trial(rec)
    _, tilt = _yaw_and_tilt(rec.object_quat[0], rec.object_quat[-1])
    assert tilt > 60.0


def test_box_off_centre_push_turns(world):
    rec = run_line_mj(world, "box", line_push((0.35 - R_TIP - 0.03, 0.035, 0.04), (1, 0, 0), 0.25))
    _check_trial(rec)
    yaw, tilt = _yaw_and_tilt(rec.object_quat[0], rec.object_quat[-1])
    assert yaw < -20.0 and tilt < 5.0


def test_cylinder_rolls_with_rotation_distance_over_radius(world):
    cyl = world.object("cylinder").shape
    rec = run_line_mj(world, "cylinder", line_push((0.4, -0.04 - R_TIP - 0.03, 0.03), (0, 1, 0), 0.25))
    _check_trial(rec)
    dist = rec.object_pos[-1, 1] - rec.object_pos[0, 1]
    rel = Rotation.from_quat(rec.object_quat[1:]) * Rotation.from_quat(rec.object_quat[:-1]).inv()
    turned = float(np.sum(rel.as_rotvec()[:, 0]))
    assert dist > 0.15
    assert abs(abs(turned) - dist / cyl.radius) < 0.1 * dist / cyl.radius
    v = np.linalg.norm(np.diff(rec.object_pos, axis=0), axis=1) * 15.0
    assert v[-5:].max() <= v[-15:-10].max() + 1e-3  # no speed gain after the finger stops


def test_polyflap_pushed_inside_upright_plate_tips_about_hinge(world):
    flap = world.object("polyflap").shape
    rec = run_line_mj(world, "polyflap", line_push((0.4 + flap.side * 0.6, 0.0, 0.08), (-1, 0, 0), 0.25))
    _check_trial(rec)
    rots = Rotation.from_quat(rec.object_quat)
    far_edge = rots.apply([flap.side, 0.0, 0.0]) + rec.object_pos
    hinge = rots.apply([-flap.thickness, 0.0, 0.0]) + rec.object_pos
    assert far_edge[:, 2].max() > 0.03
    assert hinge[int(np.argmax(far_edge[:, 2])), 2] < 0.01


def test_polyflap_pushed_low_slides(world):
    flap = world.object("polyflap").shape
    rec = run_line_mj(world, "polyflap", line_push((0.4 + flap.side * 0.6, 0.0, 0.02), (-1, 0, 0), 0.25))
    _check_trial(rec)
    _, tilt = _yaw_and_tilt(rec.object_quat[0], rec.object_quat[-1])
    assert rec.object_pos[0, 0] - rec.object_pos[-1, 0] > 0.1 and tilt < 10.0


def test_same_seed_bit_identical_for_any_jobs_and_differs_from_pybullet(world):
    a = simulate_pushes("box", "forward", 3, 5, world, jobs=1, engine="mujoco")
    b = simulate_pushes("box", "forward", 3, 5, world, jobs=2, engine="mujoco")
    c = simulate_pushes("box", "forward", 3, 6, world, jobs=1, engine="mujoco")
    p = simulate_pushes("box", "forward", 3, 5, world, jobs=1)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.object_pos, y.object_pos) and np.array_equal(x.object_quat, y.object_quat)
        assert np.array_equal(x.finger_pos, y.finger_pos)
    assert not np.array_equal(a[0].object_pos, c[0].object_pos)
    assert all(e.params["engine"] == "mujoco" for e in a) and p[0].params["engine"] == "pybullet"
    # same seed stream: the same push line (up to the engines' settled poses), a different outcome
    np.testing.assert_allclose(a[0].params["push_start"], p[0].params["push_start"], atol=2e-3)
    assert not np.allclose(a[0].object_pos[-1], p[0].object_pos[-1], atol=1e-4)


@pytest.mark.parametrize(
    ("object_id", "kind"),
    [
        ("box", "forward"),
        ("cylinder", "forward"),
        ("polyflap", "forward"),
        ("polyflap", "backward"),
        ("double_cylinder", "forward"),
        ("polyflap", "down"),
    ],
)
def test_mujoco_episode_protocol_and_no_penetration(world, object_id, kind):
    res = simulate_push(
        object_id, kind, 11, world, PushOptions(engine="mujoco", ground_truth=True), keep_recording=True
    )
    ep, rec = res.episode, res.recording
    assert ep.n_steps == 150 and ep.stamps[-1] == pytest.approx(10.0)
    assert res.penetration_max < 0.003
    assert np.linalg.norm(rec.commanded[:16] - rec.commanded[0], axis=1).max() == 0.0
    assert ep.params["engine"] == "mujoco" and ep.params["mode"] == "finger"
    assert ep.object_pos[0, 2] == pytest.approx(rec.object_pos[0, 2])
    # the object is at rest during the first still second (no creep of MuJoCo's soft friction)
    assert np.linalg.norm(rec.object_pos[15] - rec.object_pos[0]) < 1e-4


def test_mujoco_noise_is_the_world_noise(world):
    noisy = simulate_push("box", "forward", 3, world, PushOptions(engine="mujoco")).episode
    truth = simulate_push("box", "forward", 3, world, PushOptions(engine="mujoco", ground_truth=True)).episode
    err = noisy.object_pos - truth.object_pos
    # the exact poses kept beside the observed ones are the noise-free recording
    np.testing.assert_array_equal(noisy.object_pos_exact, truth.object_pos)
    # the world's (tracker) noise: per-axis std sqrt(bias^2 + white^2), correlated in time, so loose bounds
    n = world.noise
    s = float(np.hypot(n.position_bias_std, n.position_white_std))
    assert 0.5 * s < err.std() < 1.5 * s
    # the same draws as the PyBullet world for the same seed (one noise model, one seed stream)
    pb = simulate_push("box", "forward", 3, world, PushOptions(engine="pybullet")).episode
    pb_truth = simulate_push("box", "forward", 3, world, PushOptions(engine="pybullet", ground_truth=True)).episode
    np.testing.assert_allclose(err, pb.object_pos - pb_truth.object_pos, atol=1e-12)


def test_settings_and_engine_names_are_checked():
    with pytest.raises(ValidationError, match="engine 'bullet' unknown"):
        check_engine("bullet")
    with pytest.raises(ValidationError, match=r"unknown setting\(s\) \['con'\]"):
        MujocoConfig.from_dict({"con": "elliptic"})
    with pytest.raises(ValidationError, match="cone 'round' unknown"):
        MujocoConfig(cone="round")
    with pytest.raises(ValidationError, match="solref time constant"):
        MujocoConfig(solref=(0.001, 1.0))


def test_cli_simulate_mujoco_and_bag_info_names_the_engine(tmp_path, capsys):
    out = tmp_path / "mj.mcap"
    rc = main(
        [
            "simulate",
            "--engine",
            "mujoco",
            "--object",
            "cylinder",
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
    assert [e.params["engine"] for e in read_episodes(out)] == ["mujoco", "mujoco"]
    capsys.readouterr()
    assert main(["bag", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["engines"] == {"mujoco": 2} and info["sources"] == {"rig_sim": 2}
    assert bag_info(out)["episodes"] == 2


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--engine", "havok"], "engine 'havok' unknown"),
        (["--engine", "mujoco", "--arm"], "--arm and --with-images need --engine pybullet"),
        (["--engine", "mujoco", "--with-images"], "--arm and --with-images need --engine pybullet"),
    ],
)
def test_cli_bad_engine_exits_2_with_one_line(tmp_path, capsys, args, match):
    rc = main(["simulate", "--object", "box", "--pushes", "1", *args, "--out", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0]
    assert not (tmp_path / "x.mcap").exists()


def test_cli_bad_world_value_with_mujoco_exits_2(tmp_path, capsys):
    w = tmp_path / "w.yaml"
    w.write_text("objects:\n  box:\n    physics: {mass: -0.3}\n")
    rc = main(
        [
            "simulate",
            "--engine",
            "mujoco",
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
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "objects.box.physics.mass must be > 0" in err[0]


def test_finger_wedged_in_the_double_cylinder_groove_stays_within_3mm(world):
    # push 57 of seed 0 drives the finger into the groove between the two cylinders; with a
    # 10 ms contact time constant at 240 Hz it sank 9 mm into the object
    seq = np.random.SeedSequence(0).spawn(60)[57]
    res = simulate_push("double_cylinder", "forward", seq, world, PushOptions(engine="mujoco", ground_truth=True))
    assert res.penetration_max < 0.003
