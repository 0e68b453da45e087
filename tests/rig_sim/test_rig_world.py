"""World configuration loading and validation."""

from __future__ import annotations

import math

import pytest

from pushpredict_core.errors import ValidationError
from rig_sim.world import OBJECT_IDS, load_world


def test_default_world_has_all_objects_and_paper_protocol():
    w = load_world()
    assert set(OBJECT_IDS) <= set(w.objects)
    assert w.physics.time_step == pytest.approx(1 / 240) and w.physics.solver_iterations == 30
    assert w.protocol.duration == 10.0 and w.protocol.still == 1.0 and w.protocol.record_hz == 15.0
    assert (
        w.protocol.length == 0.25
        and w.protocol.length_spread == 0.05
        and w.protocol.cone_deg == 20.0
    )
    assert w.finger.radius == 0.015 and w.table_friction == 1.0
    assert w.object("polyflap").shape.fold_angle == pytest.approx(math.pi / 2)
    # the reality gap: true mass differs from the nominal one
    assert w.object("box").physics.mass != w.object("box").nominal_mass


def test_user_file_is_merged_over_default(tmp_path):
    f = tmp_path / "w.yaml"
    f.write_text(
        "objects:\n  box:\n    physics: {lateral_friction: 0.2}\n"
        "noise: {model: independent, position_std: 0.0}\n"
    )
    w = load_world(f)
    assert w.object("box").physics.lateral_friction == 0.2
    assert w.object("box").physics.mass == load_world().object("box").physics.mass
    assert w.noise.model == "independent" and w.noise.position_std == 0.0 and w.source == str(f)
    assert w.noise.rotation_std_deg == 1.0  # the old default of the independent model
    # the default world's tracker settings survive the merge
    assert w.noise.position_bias_std == load_world().noise.position_bias_std


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            "objects:\n  box:\n    physics: {lateral_friction: -0.1}\n",
            r"objects\.box\.physics\.lateral_friction must be >= 0",
        ),
        ("objects:\n  box:\n    physics: {restitution: 1.5}\n", r"restitution must be <= 1"),
        ("objects:\n  box:\n    nominal_mass: 0\n", r"objects\.box\.nominal_mass must be > 0"),
        ("finger: {radius: abc}\n", r"finger\.radius must be a finite number"),
        ("protocol: {length_spread: 0.5}\n", "length_spread must be smaller"),
        ("protocol: {object_xy: [1, 2, 3]}\n", r"protocol\.object_xy must be a list of 2"),
        ("objects:\n  box:\n    shape: {kind: torus}\n", "kind 'torus' unknown"),
        ("- just\n- a list\n", "expected a mapping"),
        ("physics: [1, 2\n", "not valid YAML"),
    ],
)
def test_invalid_world_files_raise(tmp_path, text, match):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ValidationError, match=match):
        load_world(f)


def test_unreadable_world_file_raises(tmp_path):
    with pytest.raises(ValidationError, match="cannot read"):
        load_world(tmp_path / "missing.yaml")


def test_unknown_object_raises():
    with pytest.raises(ValidationError, match="unknown object 'teapot'"):
        load_world().object("teapot")
