"""The tracker noise model: drifting bias plus white noise, its statistics, its world-file keys."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from rig_sim.noise import NoiseConfig, gauss_markov, noise_from_dict, observe, pose_errors
from rig_sim.world import load_world

RATE = 15.0


def moments(x: np.ndarray) -> dict[str, float]:
    """Variance split of a zero-mean series ``(N, d)`` modelled as bias (AR(1)) + white noise.

    For ``e = b + w``: ``rho_k = a^k sb^2 / (sb^2 + sw^2)`` for ``k >= 1``, so
    ``a = (rho_10 / rho_1)^(1/9)``, ``sb^2 = rho_1 var / a`` and ``sw^2 = var - sb^2``.
    """
    var = float(np.mean(x * x))

    def rho(k: int) -> float:
        return float(np.sum(x[k:] * x[:-k]) / np.sum(x * x))

    r1, r10 = rho(1), rho(10)
    a = (r10 / r1) ** (1.0 / 9.0)
    sb2 = r1 * var / a
    return {
        "std": math.sqrt(var),
        "lag1": r1,
        "bias_std": math.sqrt(sb2),
        "white_std": math.sqrt(var - sb2),
        "tau": -1.0 / (RATE * math.log(a)),
    }


def test_tracker_noise_statistics_match_the_configuration() -> None:
    cfg = NoiseConfig()  # the default world's values
    assert cfg == load_world().noise
    n = 60000  # 67 min at 15 Hz, x 3 axes
    t = np.arange(n) / RATE
    e_p, e_r = pose_errors(t, cfg, np.random.default_rng(123))
    a = math.exp(-1.0 / (RATE * cfg.bias_time_constant))
    for e, white, bias in (
        (e_p, cfg.position_white_std, cfg.position_bias_std),
        (e_r, math.radians(cfg.rotation_white_std_deg), math.radians(cfg.rotation_bias_std_deg)),
    ):
        m = moments(e)
        # tolerances 4-5 standard deviations of each estimate (spread over 15 seeds: 0.6 %,
        # 0.0045 absolute, 0.9 %, 0.2 %, 2.3 %)
        assert m["std"] == pytest.approx(math.hypot(white, bias), rel=0.03)
        assert m["lag1"] == pytest.approx(a * bias**2 / (bias**2 + white**2), abs=0.02)
        assert m["bias_std"] == pytest.approx(bias, rel=0.04)
        assert m["white_std"] == pytest.approx(white, rel=0.01)
        assert m["tau"] == pytest.approx(cfg.bias_time_constant, rel=0.1)
    # axes independent of each other and of the rotation errors
    c = np.corrcoef(np.hstack([e_p, e_r]).T)
    assert np.max(np.abs(c - np.eye(6))) < 0.05


def test_tracker_errors_match_the_measured_tracker_medians() -> None:
    """Median error norms are docs/tracker.md's 0.38 mm / 0.15 deg (rig-rendered box pushes)."""
    t = np.arange(20000) / RATE
    e_p, e_r = pose_errors(t, NoiseConfig(), np.random.default_rng(7))
    assert np.median(np.linalg.norm(e_p, axis=1)) == pytest.approx(0.38e-3, rel=0.05)
    assert np.degrees(np.median(np.linalg.norm(e_r, axis=1))) == pytest.approx(0.15, rel=0.05)


def test_gauss_markov_correlation_follows_the_stamps() -> None:
    rng = np.random.default_rng(5)
    tau, std = 0.5, 2.0
    dt = np.where(np.arange(39999) % 2 == 0, 0.05, 0.4)  # alternating short and long steps
    t = np.concatenate([[0.0], np.cumsum(dt)])
    x = gauss_markov(t, std, tau, rng, dims=2)
    assert x.std() == pytest.approx(std, rel=0.03)
    for first, step in ((0, 0.05), (1, 0.4)):
        k = np.arange(first, len(x) - 1, 2)  # pairs (x_k, x_k+1) that are ``step`` apart
        np.testing.assert_allclose(t[k + 1] - t[k], step)
        rho = np.sum(x[k] * x[k + 1]) / (k.size * 2 * std**2)
        assert rho == pytest.approx(math.exp(-step / tau), abs=0.03)


def test_observe_is_seeded_and_draws_a_fixed_count() -> None:
    n = 151
    t = np.arange(n) / RATE
    pos = np.tile([0.35, 0.0, 0.075], (n, 1))
    quat = Rotation.from_euler("z", np.linspace(0, 1, n)[:, None]).as_quat()
    for cfg, draws in ((NoiseConfig(), 12), (NoiseConfig(model="independent"), 6), (NoiseConfig(model="none"), 0)):
        g1, g2 = np.random.default_rng(3), np.random.default_rng(3)
        p1, q1 = observe(t, pos, quat, cfg, g1)
        p2, q2 = observe(t, pos, quat, cfg, g2)
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(q1, q2)
        ref = np.random.default_rng(3)
        ref.standard_normal(draws * n)
        assert g1.standard_normal() == ref.standard_normal()  # the stream continues in step
        # the rotation error is applied in table axes: observed = exp(e_r) * exact
        e_p, e_r = pose_errors(t, cfg, np.random.default_rng(3))
        np.testing.assert_allclose(p1, pos + e_p, atol=1e-15)
        back = (Rotation.from_quat(q1) * Rotation.from_quat(quat).inv()).as_rotvec()
        np.testing.assert_allclose(back, e_r, atol=1e-12)
    none_p, _ = observe(t, pos, quat, NoiseConfig(model="none"), np.random.default_rng(0))
    np.testing.assert_array_equal(none_p, pos)


def test_zero_bias_is_white_noise() -> None:
    cfg = replace(NoiseConfig(), position_bias_std=0.0, position_white_std=0.001)
    e_p, _ = pose_errors(np.arange(30000) / RATE, cfg, np.random.default_rng(1))
    assert e_p.std() == pytest.approx(0.001, rel=0.02)
    assert abs(np.sum(e_p[1:] * e_p[:-1]) / np.sum(e_p * e_p)) < 0.02


def test_world_file_noise_keys(tmp_path) -> None:
    f = tmp_path / "w.yaml"
    f.write_text("noise: {position_bias_std: 0.0005, bias_time_constant: 4}\n")
    w = load_world(f)
    assert w.noise.model == "tracker" and w.noise.position_bias_std == 0.0005 and w.noise.bias_time_constant == 4.0
    assert w.noise.rotation_bias_std_deg == load_world().noise.rotation_bias_std_deg  # merged over the default
    f.write_text("noise: {model: none}\n")
    assert load_world(f).noise.model == "none"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("noise: {position_bias: 0.001}\n", r"^world: unknown key\(s\) \['position_bias'\] in noise \(allowed: "),
        ("noise: {model: kalman}\n", r"noise\.model must be one of tracker, independent, none, got 'kalman'"),
        ("noise: {position_white_std: -0.001}\n", r"noise\.position_white_std must be >= 0 and <= 0\.05, got -0\.001"),
        ("noise: {rotation_bias_std_deg: 45}\n", r"noise\.rotation_bias_std_deg must be >= 0 and <= 20, got 45"),
        ("noise: {bias_time_constant: 0}\n", r"noise\.bias_time_constant must be > 0 and <= 3600, got 0"),
        ("noise: {position_bias_std: .nan}\n", r"noise\.position_bias_std must be a finite number"),
        ("noise: {position_bias_std: yes}\n", r"noise\.position_bias_std must be a finite number, got True"),
        ("noise: {position_std: 0.004}\n", r"noise\.position_std applies to noise\.model 'independent' only"),
        ("noise: [1, 2]\n", r"world: 'noise' must be a mapping"),
    ],
)
def test_bad_noise_keys_are_rejected_in_one_line(tmp_path, text: str, match: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ValidationError, match=match) as info:
        load_world(f)
    assert "\n" not in str(info.value)


def test_noise_from_dict_defaults() -> None:
    assert noise_from_dict({}) == NoiseConfig()
    assert noise_from_dict({"model": "independent", "position_std": 0.001}).position_std == 0.001
