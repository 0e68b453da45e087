"""HYBRID-KDEF-GA: the tuned engine plus a learned residual, against the engine alone; files, bad inputs."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose
from pushpredict_core.metrics import push_errors, step_errors
from pushpredict_core.modelfile import load_model as _load_model
from pushpredict_core.modelfile import save_model
from pushpredict_core.predictors.base import get_predictor_class
from pushpredict_core.predictors.base import make_predictor as _make_predictor
from pushpredict_core.transforms import canonical_quat
from pushpredict_data.bags import write_episodes
from rig_sim.objects import resting_height
from rig_sim.predictor import PhysicsTuning
from rig_sim.replay import replay
from rig_sim.world import ObjectPhysics, load_world

#: the engine is held at a lateral friction of 0.2; the data come from the same engine at 0.8
WRONG = {"grid": "smoke", "lateral_friction": [0.2], "spinning_friction": [0.02], "tune_episodes": 2}
FAST = {"m_max": 30, "bandwidths": "rule-of-thumb"}


def load_model(path: Path) -> tuple[Any, dict[str, Any]]:
    """The model files' ``load_model``, typed loosely as :func:`make_predictor`."""
    return _load_model(path)


def make_predictor(name: str, **settings: Any) -> Any:
    """The registry's ``make_predictor``, typed loosely: the tests read the hybrid's own attributes."""
    return _make_predictor(name, **settings)


#: lateral offsets (m) of the straight pushes, and their directions (deg from +x)
OFFSETS = (-0.02, 0.02, -0.01, 0.01, 0.0, 0.015)
ANGLES = (25.0, -25.0, 20.0, -20.0, 22.0, -18.0)


def _line_episode(offset: float, angle: float, phys: ObjectPhysics) -> Episode:
    """A straight push of the box at 4 cm height (1 s still, 8 s at 2.5 cm/s, 1 s still; 15 Hz), the
    box's motion replayed by the nominal engine with ``phys``."""
    world = load_world()
    shape = world.object("box").shape
    t = np.arange(151) / 15.0
    d = np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle)), 0.0])
    s = np.clip(t - 1.0, 0.0, 8.0) * 0.025
    start = np.array([0.4, offset, 0.04]) - (0.05 + 0.015 + 0.02) * d
    finger = start + s[:, None] * d
    fq = np.tile([0.0, 0.0, 0.0, 1.0], (151, 1))
    p0, q0 = np.array([0.4, 0.0, resting_height(shape)]), np.array([0.0, 0.0, 0.0, 1.0])
    pos, quat = replay(shape, finger, p0, q0, phys)
    return Episode(stamps=t, finger_pos=finger, finger_quat=fq, object_pos=pos, object_quat=quat, object_id="box",
                   shape=shape, kind="forward", source="test", object_pos_exact=pos, object_quat_exact=quat)


@pytest.fixture(scope="module")
def data() -> list[Episode]:
    """Six straight pushes of a box whose friction is 0.8 (the engine's held at 0.2 below)."""
    phys = ObjectPhysics(mass=load_world().object("box").nominal_mass, lateral_friction=0.8,
                         spinning_friction=0.02)
    return [_line_episode(o, a, phys) for o, a in zip(OFFSETS, ANGLES, strict=True)]


def _rollout(m: Any, ep: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p, q, c = m.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0], rng=3)
    return p[0], q[0], c[0]


def _error(ep: Episode, p: np.ndarray, q: np.ndarray) -> float:
    pts = ep.shape.sample_points(100, rng=np.random.default_rng(0))
    e, r = step_errors(ep.object_pos, ep.object_quat, p, q, pts)
    return push_errors(e, r).e_av_norm


def test_without_relevant_data_the_hybrid_is_the_engine(data: list[Episode]) -> None:
    """A correction that finds no training sample within its cut-off leaves every step to the
    engine: the rollout is the physics baseline's, bit for bit, with confidence 0."""
    phys = make_predictor("physics", **WRONG).fit(data[:2])
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST, max_distance=1e-3).fit(data[:2])
    assert hyb.tuned_ == phys.tuned_
    for ep in data[3:]:
        p, q, c = _rollout(hyb, ep)
        rp, rq, _rc = _rollout(phys, ep)
        np.testing.assert_array_equal(p, rp)
        np.testing.assert_allclose(np.abs(np.sum(q * rq, axis=1)), 1.0, atol=1e-12)  # signs canonicalised
        assert np.all(c[1:] == 0.0)


def test_a_hybrid_of_a_wrongly_tuned_engine_corrects_towards_the_data(data: list[Episode]) -> None:
    """Trained on pushes of a box with 4x the engine's friction, the hybrid predicts the held-out
    pushes better than the engine alone."""
    train, test = data[:4], data[4:]
    phys = make_predictor("physics", **WRONG).fit(train)
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST).fit(train)
    e_phys = [_error(ep, *_rollout(phys, ep)[:2]) for ep in test]
    e_hyb = [_error(ep, *_rollout(hyb, ep)[:2]) for ep in test]
    assert np.mean(e_hyb) < 0.7 * np.mean(e_phys), (e_hyb, e_phys)


def test_resync_tol_keeps_the_engine_on_its_own_object_and_the_corrections(
    data: list[Episode], monkeypatch: pytest.MonkeyPatch
) -> None:
    """With resync_tol the engine's object is put back on the prediction only when they drift apart by
    more than the tolerance, yet the corrections still accumulate: the rollout stays near the one that
    resets the engine after every corrected step and far from the uncorrected engine."""
    from rig_sim.stepper import StepEngine

    train, ep = data[:4], data[4]
    phys = make_predictor("physics", **WRONG).fit(train)
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST).fit(train)
    calls = {"n": 0}
    real = StepEngine.set_object

    def counted(self: Any, *a: Any, **k: Any) -> Any:
        calls["n"] += 1
        return real(self, *a, **k)

    monkeypatch.setattr(StepEngine, "set_object", counted)
    runs = {}
    for tol in (0.0, 0.004):
        hyb.resync_tol = tol
        calls["n"] = 0
        runs[tol] = (_rollout(hyb, ep)[0], calls["n"])
    (p0, n0), (p4, n4) = runs[0.0], runs[0.004]
    assert n0 > 50 and n4 < n0 / 3, (n0, n4)  # the engine is reset far less often
    engine_only = _rollout(phys, ep)[0]
    gap_corrections = np.linalg.norm(p0[-1] - engine_only[-1])
    assert gap_corrections > 0.02  # the learner moves the final pose by centimetres (friction 4x the engine's)
    assert np.linalg.norm(p4[-1] - p0[-1]) < 0.3 * gap_corrections  # and keeps doing so with the tolerance


def test_model_file_round_trip_predicts_identically(data: list[Episode], tmp_path: Path) -> None:
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST).fit(data[:2])
    path = save_model(tmp_path / "hyb.npz", hyb)
    again, meta = load_model(path)
    assert meta["predictor"] == "HYBRID-KDEF-GA" and again.tuned_ == hyb.tuned_
    ep = data[2]
    a, b = _rollout(hyb, ep), _rollout(again, ep)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    f, f1 = Pose(ep.finger_pos[:3], ep.finger_quat[:3]), Pose(ep.finger_pos[1:4], ep.finger_quat[1:4])
    o = Pose(ep.object_pos[:3], ep.object_quat[:3])
    s1, c1 = hyb.sample(f, f1, o, 4, np.random.default_rng(1))
    s2, c2 = again.sample(f, f1, o, 4, np.random.default_rng(1))
    assert s1.p.shape == (3, 4, 3) and s1.q.shape == (3, 4, 4)
    np.testing.assert_array_equal(s1.p, s2.p)
    np.testing.assert_array_equal(c1, c2)


def test_sample_without_relevant_data_gives_the_engine_proposal(data: list[Episode]) -> None:
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST, max_distance=1e-3).fit(data[:1])
    ep = data[1]
    f, f1 = Pose(ep.finger_pos[:2], ep.finger_quat[:2]), Pose(ep.finger_pos[1:3], ep.finger_quat[1:3])
    o = Pose(ep.object_pos[:2], ep.object_quat[:2])
    s, c = hyb.sample(f, f1, o, 3, np.random.default_rng(0))
    prop = hyb.engine_.propose(hyb, f, f1, o)
    np.testing.assert_allclose(s.p, np.broadcast_to(prop.p[:, None], s.p.shape), atol=1e-12)
    assert np.all(c == 0.0)


def test_gain_zero_is_the_engine_bit_for_bit(data: list[Episode], monkeypatch: pytest.MonkeyPatch) -> None:
    """With gain 0 the hybrid (with relevant data, whose full correction moves the box by centimetres)
    predicts exactly what ``physics`` predicts and never moves the engine's object; gain 1 is the default."""
    from rig_sim.stepper import StepEngine

    train, ep = data[:4], data[4]
    phys = make_predictor("physics", **WRONG).fit(train)
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST, gain=0.0).fit(train)
    calls = {"n": 0}
    real = StepEngine.set_object

    def counted(self: Any, *a: Any, **k: Any) -> Any:
        calls["n"] += 1
        return real(self, *a, **k)

    monkeypatch.setattr(StepEngine, "set_object", counted)
    p, q, c = _rollout(hyb, ep)
    rp, rq, _rc = _rollout(phys, ep)
    assert calls["n"] == 1  # placing the object before the push (settle); never after a step
    np.testing.assert_array_equal(p, rp)
    np.testing.assert_array_equal(q, canonical_quat(rq))
    assert np.all(c[1:] == 0.0)
    hyb.gain = 1.0
    full = _rollout(hyb, ep)[0]
    assert calls["n"] > 50 and np.linalg.norm(full[-1] - rp[-1]) > 0.02  # the same model, corrected
    hyb.gain = 0.5
    half = _rollout(hyb, ep)[0]
    d_half, d_full = np.linalg.norm(half[-1] - rp[-1]), np.linalg.norm(full[-1] - rp[-1])
    assert 0.2 * d_full < d_half < 0.9 * d_full, (d_half, d_full)  # half the residual: part of the way
    f, f1 = Pose(ep.finger_pos[40:42], ep.finger_quat[40:42]), Pose(ep.finger_pos[41:43], ep.finger_quat[41:43])
    o = Pose(ep.object_pos[40:42], ep.object_quat[40:42])
    half_s = hyb.sample(f, f1, o, 3, np.random.default_rng(0))[0]  # gain 0.5: the same draws, half the residual
    hyb.gain = 1.0
    one_s = hyb.sample(f, f1, o, 3, np.random.default_rng(0))[0]
    prop = hyb.engine_.propose(hyb, f, f1, o)
    half_d = np.linalg.norm(half_s.p - prop.p[:, None], axis=-1)
    one_d = np.linalg.norm(one_s.p - prop.p[:, None], axis=-1)
    assert half_s.p.shape == (2, 3, 3) and np.all(np.isfinite(half_s.q))
    np.testing.assert_allclose(half_d, 0.5 * one_d, rtol=0.05, atol=1e-6)
    hyb.gain = 0.0
    s, cs = hyb.sample(f, f1, o, 3, np.random.default_rng(0))
    prop = hyb.engine_.propose(hyb, f, f1, o)
    np.testing.assert_array_equal(s.p, np.broadcast_to(prop.p[:, None], s.p.shape))
    assert np.all(cs == 0.0)


def _short(ep: Episode, n: int) -> Episode:
    """The first ``n`` steps of a push."""
    cut = ["stamps", "finger_pos", "finger_quat", "object_pos", "object_quat", "object_pos_exact", "object_quat_exact"]
    return replace(ep, **{k: getattr(ep, k)[: n + 1] for k in cut})


def _noisy(ep: Episode, rng: np.random.Generator) -> Episode:
    """The push with independent noise on the recorded poses (4 mm, about 3 degrees about z)."""
    from scipy.spatial.transform import Rotation

    n = ep.object_pos.shape[0]
    pos = ep.object_pos + rng.normal(0.0, 0.004, (n, 3)) * [1.0, 1.0, 0.0]
    turn = Rotation.from_rotvec(np.outer(rng.normal(0.0, np.radians(3.0), n), [0.0, 0.0, 1.0]))
    quat = (turn * Rotation.from_quat(ep.object_quat)).as_quat()
    return replace(ep, object_pos=pos, object_quat=quat)


AUTO = {"gain": "auto", "gain_folds": 2, "gain_pushes": 2}


def test_auto_gain_is_zero_where_the_residual_is_pure_noise() -> None:
    """Pushes made by the engine itself (same friction), recorded with noise: the residual the learner
    sees is noise, every correction adds error, and the held-out rollouts choose gain 0."""
    phys = ObjectPhysics(mass=load_world().object("box").nominal_mass, lateral_friction=0.2, spinning_friction=0.02)
    rng = np.random.default_rng(7)
    eps = [_noisy(_short(_line_episode(o, a, phys), 75), rng) for o, a in zip(OFFSETS[:4], ANGLES[:4], strict=True)]
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST, **AUTO).fit(eps)
    sel = hyb.correction_summary()["selection"]
    assert hyb.gain_in_use() == 0.0, sel
    scores = {s["gain"]: s["e_av_norm"] for s in sel["scores"]}
    assert sel["pushes"] == 2 and sel["folds"] == 2 and sorted(scores) == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert scores[1.0] > scores[0.0] + 0.05, scores  # the full residual clearly adds error


def test_auto_gain_corrects_a_wrongly_tuned_engine_and_is_kept_in_the_model_file(
    data: list[Episode], tmp_path: Path
) -> None:
    """On the friction mismatch (data 0.8, engine 0.2) the held-out rollouts choose a gain above 0; the
    chosen values are written into the model file and the reloaded model predicts identically."""
    train = [_short(ep, 55) for ep in data]  # 3 folds: each held-out push has pushes of its side of 0 deg
    hyb = make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST, gain="auto", gain_folds=3, gain_pushes=3,
                         resync_tol="auto").fit(train)
    summary = hyb.correction_summary()
    sel = summary["selection"]
    assert hyb.gain_in_use() >= 0.75, sel
    assert hyb.resync_tol_in_use() in (0.0, 0.005) and len(sel["scores"]) == 9 and sel["pushes"] == 3
    zero = [s["e_av_norm"] for s in sel["scores"] if s["gain"] == 0.0]
    full = [s["e_av_norm"] for s in sel["scores"] if s["gain"] == 1.0]
    assert len(zero) == 1 and min(full) < zero[0] - 0.05, sel  # the correction clearly removes error
    path = save_model(tmp_path / "auto.npz", hyb)
    again, meta = load_model(path)
    assert meta["settings"]["gain"] == "auto" and meta["state"]["correction"]["gain"] == hyb.gain_in_use()
    assert again.correction_summary() == summary
    ep = data[0]
    for x, y in zip(_rollout(hyb, ep), _rollout(again, ep), strict=True):
        np.testing.assert_array_equal(x, y)
    arrays, meta = hyb.get_state()
    meta["state"]["correction"]["gain"] = 1.5
    with pytest.raises(ValidationError, match=r"gain in the model file must be in \[0, 1\], got 1.5"):
        get_predictor_class("HYBRID-KDEF-GA").from_state(arrays, meta)


def test_state_smoothing_learns_the_residual_from_smoothed_states(data: list[Episode]) -> None:
    """With state_smoothing the residual's training targets come from smoothed recorded poses: on noisy
    recordings their spread shrinks; the engine is still tuned on the poses as recorded."""
    rng = np.random.default_rng(3)
    noisy = [_noisy(_short(ep, 55), rng) for ep in data[:2]]
    tuning = {**WRONG, "lateral_friction": [0.2, 0.8]}
    raw = make_predictor("HYBRID-KDEF-GA", **tuning, **FAST).fit(noisy)
    smooth = make_predictor("HYBRID-KDEF-GA", **tuning, **FAST, state_smoothing=15).fit(noisy)
    assert smooth.tuned_ == raw.tuned_ == make_predictor("physics", **tuning).fit(noisy).tuned_
    y_raw, y_smooth = raw.factors_[0].Y_, smooth.factors_[0].Y_
    assert y_raw.shape == y_smooth.shape
    spread = [float(np.linalg.norm(np.std(y[:, :2], axis=0))) for y in (y_raw, y_smooth)]
    assert spread[1] < 0.5 * spread[0], spread  # 4 mm noise on every recorded pose, mostly filtered out


def _state(data: list[Episode]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    return make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST).fit(data[:1]).get_state()


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m["state"]["engine"]["tuned"].update(lateral_friction=-1.0), "tuned lateral_friction"),
        (lambda m: m["state"]["engine"]["tuned"].pop("restitution"), "tuned engine parameters missing"),
        (lambda m: m["state"]["engine"].update(rate_hz=7.0), "does not divide"),
        (lambda m: m["state"]["engine"].update(finger_radius=2.0), "finger_radius"),
        (lambda m: m["state"].pop("engine"), "no engine parameters"),
        (lambda m: m["state"].update(factors=["global"]), "factors"),
    ],
)
def test_bad_model_state_is_refused(data: list[Episode], edit: Any, match: str) -> None:
    arrays, meta = _state(data)
    edit(meta)
    with pytest.raises(ValidationError, match=match):
        get_predictor_class("HYBRID-KDEF-GA").from_state(arrays, meta)


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"estimator": "median"}, "estimator"),
        ({"prior_weight": -1.0}, "prior_weight"),
        ({"prior_weight": True}, "prior_weight"),
        ({"grid": "huge"}, "unknown grid"),
        ({"lateral_friction": [-0.1]}, "finite and >= 0"),
        ({"tune_episodes": 0}, "tune_episodes"),
        ({"grid": "huge"}, "HYBRID-KDEF-GA: unknown grid 'huge'"),  # the hybrid names itself
        ({"seed": -2}, "HYBRID-KDEF-GA: seed must be an integer >= 0"),
        ({"restitution": 0.1}, "HYBRID-KDEF-GA: restitution must be a list of numbers"),
        ({"param": "matrix"}, "param"),
        ({"resync_tol": -0.001}, "resync_tol"),
        ({"resync_tol": 0.5}, "resync_tol"),
        ({"resync_tol": True}, "resync_tol"),
        ({"resync_tol": "automatic"}, r"resync_tol must be in \[0, 0.05\] m or \"auto\""),
        ({"gain": -0.1}, r"HYBRID-KDEF-GA: gain must be in \[0, 1\] or \"auto\", got -0.1"),
        ({"gain": 1.5}, "gain must be in"),
        ({"gain": True}, "gain must be in"),
        ({"gain": "Auto"}, "gain must be in"),
        ({"gain": None}, "gain must be in"),
        ({"gain_folds": 1}, r"gain_folds must be an integer in \[2, 20\]"),
        ({"gain_folds": 2.5}, "gain_folds must be an integer"),
        ({"gain_pushes": 0}, r"gain_pushes must be an integer in \[1, 1000\]"),
        ({"gain_rule": "best"}, r"gain_rule 'best' not one of \('one-se', 'min'\)"),
        ({"state_smoothing": 4}, r"state_smoothing must be 0 \(off\) or an odd integer in \[3, 61\], got 4"),
        ({"state_smoothing": 1}, "state_smoothing must be"),
        ({"state_smoothing": 63}, "state_smoothing must be"),
        ({"state_smoothing": True}, "state_smoothing must be"),
    ],
)
def test_bad_settings_are_refused(data: list[Episode], settings: dict[str, Any], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        make_predictor("HYBRID-KDEF-GA", **{**WRONG, **FAST, **settings}).fit(data[:1])


def test_episodes_of_another_rate_are_refused(data: list[Episode]) -> None:
    ep = data[0]
    uneven = replace(ep, stamps=ep.stamps * np.linspace(1.0, 1.5, ep.stamps.size))
    with pytest.raises(ValidationError, match="constant rate"):
        make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST).fit([uneven])
    slow = replace(ep, stamps=ep.stamps * 15.0 / 7.0)  # 7 Hz does not divide 240 Hz
    with pytest.raises(ValidationError, match="does not divide"):
        make_predictor("HYBRID-KDEF-GA", **WRONG, **FAST).fit([slow])


def test_cli_trains_evaluates_and_refuses_bad_settings(data: list[Episode], tmp_path: Path) -> None:
    bag = tmp_path / "box.mcap"
    write_episodes(bag, data[:2])
    cli = [sys.executable, "-m", "pushpredict.cli"]
    model = tmp_path / "hyb.npz"
    r = subprocess.run([*cli, "train", "--predictor", "HYBRID-KDEF-GA", "--param", "quat", "--bandwidths",
                        "rule-of-thumb", "--set", 'grid="smoke"', "--set", "lateral_friction=[0.5]",
                        "--set", "tune_episodes=1", "--data", str(bag), "--out", str(model)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([*cli, "evaluate", "--model", str(model), "--data", str(bag), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)  # evaluate --json: the scores
    r = subprocess.run([*cli, "train", "--predictor", "HYBRID-KDEF-GA", "--param", "quat", "--set",
                        "prior_weight=-3", "--data", str(bag), "--out", str(tmp_path / "bad.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.strip().splitlines() if "pybullet build time" not in ln]  # PyBullet's import line
    assert len(err) == 1 and "prior_weight must be in" in err[0]
    r = subprocess.run([*cli, "train", "--predictor", "HYBRID-KDEF-GA", "--param", "quat", "--set",
                        'gain="always"', "--data", str(bag), "--out", str(tmp_path / "bad.npz")],
                       capture_output=True, text=True, timeout=120)
    err = [ln for ln in r.stderr.strip().splitlines() if "pybullet build time" not in ln]
    assert r.returncode == 2 and len(err) == 1 and 'gain must be in [0, 1] or "auto"' in err[0], r.stderr


def test_cli_train_prints_the_chosen_gain(data: list[Episode], tmp_path: Path) -> None:
    bag = tmp_path / "short.mcap"
    write_episodes(bag, [_short(ep, 30) for ep in data[:2]])
    cli = [sys.executable, "-m", "pushpredict.cli", "train", "--predictor", "HYBRID-KDEF-GA", "--param", "quat",
           "--bandwidths", "rule-of-thumb", "--set", 'grid="smoke"', "--set", "lateral_friction=[0.2]",
           "--set", "tune_episodes=1", "--set", 'gain="auto"', "--data", str(bag)]
    r = subprocess.run([*cli, "--out", str(tmp_path / "a.npz")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("correction:")]
    assert len(line) == 1 and "chosen on 2 held-out pushes (2 folds)" in line[0] and "gain 0)" in line[0], r.stdout
    r = subprocess.run([*cli, "--out", str(tmp_path / "b.npz"), "--json"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    corr = json.loads(r.stdout)["correction"]
    assert corr["gain"] in (0.0, 0.25, 0.5, 0.75, 1.0) and corr["selection"]["pushes"] == 2


# ------------------------------------------------------------------ settings interface
#: The settings interface as it was before the engine's tuning settings got their one owner
#: (rig_sim.predictor.PhysicsTuning, shared with ``physics``), captured from that code.
DEFAULT_SETTINGS = {
    "grid": "quick", "lateral_friction": None, "spinning_friction": None, "rolling_friction": None,
    "restitution": None, "tune_episodes": 8, "seed": 0,
    "scene": "auto", "surface_friction": None, "pusher_friction": None,  # added with the MCube scene
    "estimator": "mean", "prior_weight": 2.0,
    "resync_tol": 0.0,  # added after the v1 model file below (which loads with this default)
    "gain": 1.0, "gain_folds": 3, "gain_pushes": 10, "gain_rule": "one-se", "state_smoothing": 0,  # (likewise)
    "param": "quat", "H": 1.0, "m_max": 100, "finger_radius": 0.015, "env_frames": None, "index": "tree",
    "min_bandwidth": 0.0005, "max_distance": 5.0, "population": 24, "generations": 20, "crossover": 0.8,
    "weight": 0.6, "tol": 0.001, "patience": 3, "bandwidths": "learned", "bandwidth_scales": None,
    "selection_budget": 120.0, "selection_holdout": 0.1, "selection_steps": 600, "selection_evaluations": 80,
    "contact_constraint": True, "contact_tolerance": 0.001, "support_gap": 0.003, "fall_rate_deg": None,
    "finger_slack": 0.0,  # the hybrid resolves every penetration, as before (KDEF's default is 3 mm)
    "engine": "fast",  # the kernel predictors' default since issue 16 part 1 (was "compiled")
    "neighbour_eps": 0.0,  # the exact neighbour search (issue 16); the v1 file loads with it
}
#: the customised hybrid of tests/data/models/hybrid-kdef-ga-v1.npz (differences from the defaults)
CUSTOM: dict[str, Any] = {
    "grid": "smoke", "lateral_friction": [0.2], "spinning_friction": [0.02], "tune_episodes": 2, "seed": 1,
    "prior_weight": 3.0, "m_max": 30, "bandwidths": "rule-of-thumb",
}
MODELS = Path(__file__).parents[1] / "data" / "models"
TUNING = ("grid", "lateral_friction", "spinning_friction", "rolling_friction", "restitution", "tune_episodes", "seed",
          "scene", "surface_friction", "pusher_friction")


def test_the_flat_settings_interface_is_unchanged() -> None:
    names = get_predictor_class("HYBRID-KDEF-GA").setting_names()
    assert names == list(DEFAULT_SETTINGS)
    default = make_predictor("HYBRID-KDEF-GA").get_settings()
    assert default == DEFAULT_SETTINGS and list(default) == names
    custom = make_predictor("HYBRID-KDEF-GA", **CUSTOM).get_settings()
    assert custom == {**DEFAULT_SETTINGS, **CUSTOM} and list(custom) == names


def test_the_hybrid_tunes_its_engine_with_the_physics_baselines_tuning_settings() -> None:
    hyb = make_predictor("HYBRID-KDEF-GA", **CUSTOM)
    tuning = {k: v for k, v in CUSTOM.items() if k in TUNING}
    phys = make_predictor("physics", **tuning)
    assert isinstance(hyb.tuning, PhysicsTuning) and hyb.tuning == phys.tuning == PhysicsTuning(**tuning)
    assert make_predictor("HYBRID-KDEF-GA").tuning == PhysicsTuning()
    engine = hyb._physics(30.0)
    assert engine.tuning == hyb.tuning and engine.rate_hz == 30.0  # its scene too (auto: mcube for MIT pushes)
    assert {k: DEFAULT_SETTINGS[k] for k in TUNING} == PhysicsTuning().to_dict()  # one set of defaults


def test_a_model_file_written_before_the_tuning_object_loads_and_predicts_identically() -> None:
    """tests/data/models/hybrid-kdef-ga-v1.npz was written by the code before PhysicsTuning (see the README there)."""
    m, meta = load_model(MODELS / "hybrid-kdef-ga-v1.npz")
    # written when "compiled" was the default engine; the file keeps it
    assert m.name == "HYBRID-KDEF-GA" and m.get_settings() == {**DEFAULT_SETTINGS, **CUSTOM, "engine": "compiled"}
    # the file predates resync_tol, the correction gain, the MCube scene's settings and neighbour_eps
    assert {**meta["settings"], "resync_tol": 0.0, "scene": "auto", "surface_friction": None,
            "pusher_friction": None, "gain": 1.0, "gain_folds": 3, "gain_pushes": 10,
            "gain_rule": "one-se", "state_smoothing": 0, "neighbour_eps": 0.0,
            "finger_slack": 0.0} == m.get_settings()
    assert m.correction_summary() == {"gain": 1.0, "resync_tol": 0.0, "selection": None}
    with np.load(MODELS / "hybrid-kdef-ga-v1.expected.npz") as z:
        want = {k: z[k] for k in z.files}
    pos, quat, conf = m.rollout(want["finger_pos"], want["finger_quat"], want["object_pos0"], want["object_quat0"],
                                rng=3)
    # the same to the last bits: numpy's AVX-512 kernels (exp, trigonometry) round some results one ulp
    # apart from the AVX2 ones of the machine that wrote the file (bit for bit there, and here with
    # NPY_DISABLE_CPU_FEATURES set to the AVX-512 features; tests/data/models/README.md)
    for got, key in ((pos, "pos"), (quat, "quat"), (conf, "conf")):
        np.testing.assert_allclose(got, want[key], rtol=1e-12, atol=1e-15)
