"""Scoring on exact poses: rollouts start from the observed pose, errors use the exact one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict.cli import main
from pushpredict.evaluation import evaluate, ground_truth_of, push_scores, rollout_episodes
from pushpredict_core.episode import Episode, make_episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.predictors.base import make_predictor
from pushpredict_core.shapes import Box
from pushpredict_data.bags import write_episodes

N_POINTS = 50
R_MIN = 0.01


def pushed_box(seed: int, exact: bool = True) -> Episode:
    """A box pushed 8 cm along x while turning 20 degrees (exact), observed with a drifting offset."""
    rng = np.random.default_rng(seed)
    n = 31
    t = np.arange(n) / 15.0
    s = np.clip((t - 0.3) / 1.5, 0.0, 1.0)  # still, then moving
    pos = np.column_stack([0.35 + 0.08 * s, 0.01 * s, np.full(n, 0.075)])
    rot = Rotation.from_euler("z", (20.0 * s + 10.0 * seed)[:, None], degrees=True)
    # observed = exact + a slowly drifting offset of a few mm and ~1.5 degrees
    drift = np.cumsum(rng.normal(scale=0.0008, size=(n, 3)), axis=0) + np.array([0.004, -0.003, 0.0])
    obs_rot = Rotation.from_rotvec(np.tile([0.0, 0.0, np.radians(1.5)], (n, 1))) * rot
    finger = pos - [0.08, 0.0, 0.0]
    return make_episode(
        t,
        finger,
        np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        pos + drift,
        obs_rot.as_quat(),
        object_id="box",
        shape=Box(),
        kind="forward",
        object_pos_exact=pos if exact else None,
        object_quat_exact=rot.as_quat() if exact else None,
    )


def reference_e_av_norm(
    truth_pos: np.ndarray, truth_quat: np.ndarray, pred_pos: np.ndarray, pred_quat: np.ndarray, points: np.ndarray
) -> float:
    """E_av^norm of one push written out from the paper's eqs. 28-30 with scipy rotations."""
    true_pts = [Rotation.from_quat(q).apply(points) + p for p, q in zip(truth_pos, truth_quat, strict=True)]
    pred_pts = [Rotation.from_quat(q).apply(points) + p for p, q in zip(pred_pos, pred_quat, strict=True)]
    ratios = []
    for k in range(1, len(true_pts)):
        e_t = np.mean(np.linalg.norm(pred_pts[k] - true_pts[k], axis=1))
        r_t = np.mean(np.linalg.norm(true_pts[k] - true_pts[0], axis=1))
        ratios.append(e_t / max(r_t, R_MIN))
    return float(np.mean(ratios))


def points_of(ep: Episode, k: int, seed: int = 0) -> np.ndarray:
    return ep.shape.sample_points(N_POINTS, rng=np.random.default_rng([seed, k]))


def test_scores_use_exact_poses_and_rollouts_start_from_the_observed_pose() -> None:
    eps = [pushed_box(1), pushed_box(2)]
    static = make_predictor("static").fit(eps)
    preds = rollout_episodes(static, eps, 0)
    for ep, (p, _q, _c) in zip(eps, preds, strict=True):
        # the prediction starts where the tracker saw the object, not at the exact pose
        np.testing.assert_allclose(p, np.tile(ep.object_pos[0], (ep.n_steps + 1, 1)))
        assert np.linalg.norm(p[0] - ep.object_pos_exact[0]) > 0.004
    scores = push_scores(eps, preds, n_points=N_POINTS, seed=0, r_min=R_MIN)
    observed = push_scores(eps, preds, n_points=N_POINTS, seed=0, r_min=R_MIN, truth="observed")
    for k, (ep, (p, q, _c)) in enumerate(zip(eps, preds, strict=True)):
        want = reference_e_av_norm(ep.object_pos_exact, ep.object_quat_exact, p, q, points_of(ep, k))
        want_obs = reference_e_av_norm(ep.object_pos, ep.object_quat, p, q, points_of(ep, k))
        assert scores[k].e_av_norm == pytest.approx(want, rel=1e-9)
        assert observed[k].e_av_norm == pytest.approx(want_obs, rel=1e-9)
        assert abs(want - want_obs) > 0.02  # the two ground truths really differ here
    summary = evaluate(static, eps, rng=0, n_points=N_POINTS)
    default_r_min = push_scores(eps, preds, n_points=N_POINTS)
    assert summary.E_av_norm == pytest.approx(np.mean([s.e_av_norm for s in default_r_min]))
    assert ground_truth_of(eps) == "exact" and ground_truth_of(eps, "observed") == "observed"


def test_episodes_without_exact_poses_are_scored_on_observed_ones() -> None:
    real = [pushed_box(3, exact=False)]
    pred = [(real[0].object_pos, real[0].object_quat)]
    assert push_scores(real, pred, n_points=N_POINTS)[0].e_av_norm == 0.0
    assert ground_truth_of(real) == "observed"
    assert ground_truth_of([*real, pushed_box(4)]) == "mixed"
    with pytest.raises(ValidationError, match="ground truth: expected one of exact, observed"):
        push_scores(real, pred, truth="perfect")


def test_cli_evaluate_names_its_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    eps = [pushed_box(k) for k in range(3)]
    write_episodes(tmp_path / "sim.mcap", eps)
    write_episodes(tmp_path / "real.mcap", [e.observed_only() for e in eps])
    model = tmp_path / "static.npz"
    assert main(["train", "--predictor", "static", "--data", str(tmp_path / "sim.mcap"), "--out", str(model)]) == 0
    capsys.readouterr()
    out = {}
    for bag, truth in (("sim", "exact"), ("sim", "observed"), ("real", "exact")):
        args = ["evaluate", "--model", str(model), "--data", str(tmp_path / f"{bag}.mcap"), "--json"]
        assert main([*args, "--ground-truth", truth]) == 0
        out[bag, truth] = json.loads(capsys.readouterr().out)
    assert out["sim", "exact"]["ground_truth"] == "exact"
    assert out["sim", "observed"]["ground_truth"] == "observed"
    assert out["real", "exact"]["ground_truth"] == "observed"  # real data: observed poses only
    # observed-only bag scores like the simulated bag scored on observed poses
    assert out["real", "exact"]["E_av_norm"] == pytest.approx(out["sim", "observed"]["E_av_norm"])
    assert out["sim", "exact"]["E_av_norm"] != pytest.approx(out["sim", "observed"]["E_av_norm"], abs=0.01)
    assert main(["evaluate", "--model", str(model), "--data", str(tmp_path / "sim.mcap")]) == 0
    assert "(exact ground truth)" in capsys.readouterr().out
