"""Observation noise of the simulated pose tracker: what the rig records instead of the exact pose.

Two models, chosen by the world file's ``noise.model`` (``rig_sim/worlds/default.yaml``,
documented in ``docs/rig.md``):

``tracker`` (default)
    What the project's marker tracker does (``docs/tracker.md``): a slowly drifting bias
    plus white noise, independently per axis, for position and rotation.  The bias is a
    first-order Gauss-Markov (discrete Ornstein-Uhlenbeck) process with stationary
    standard deviation ``sigma_b`` and time constant ``tau``::

        b_0 ~ N(0, sigma_b^2)
        b_k = a_k b_{k-1} + sqrt(1 - a_k^2) sigma_b xi_k,   a_k = exp(-(t_k - t_{k-1}) / tau)
        e_k = b_k + w_k,                                   w_k ~ N(0, sigma_w^2)

    so ``e`` has variance ``sigma_b^2 + sigma_w^2`` and, at a constant step ``dt``,
    lag-1 autocorrelation ``exp(-dt / tau) sigma_b^2 / (sigma_b^2 + sigma_w^2)``.

``independent``
    The earlier model: ``e_k ~ N(0, sigma^2)`` independent per frame (2 mm / 1 degree).

``none``
    Observed poses are the exact ones.

Errors are in the table frame ``O``: the observed position is ``p + e_p`` (m) and the
observed orientation ``exp(e_r) R`` with ``e_r`` a rotation vector in table axes (rad).
:func:`observe` is the one entry point for a simulation engine: give it a trial's exact
poses, stamps and generator, and it returns the observed poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError

FloatArray = NDArray[np.float64]
NOISE_MODELS = ("tracker", "independent", "none")


@dataclass(frozen=True)
class NoiseConfig:
    """Tracker noise on recorded object poses (section ``noise`` of a world file).

    ``model`` selects ``tracker`` (drifting bias + white noise), ``independent``
    (independent per frame) or ``none``.  Per-axis standard deviations: positions in
    metres, rotations in degrees (of a rotation vector's axis); ``bias_time_constant``
    in seconds.  Each model uses only its own keys.
    """

    model: str = "tracker"
    # model "tracker"
    position_white_std: float = 0.00016
    position_bias_std: float = 0.00019
    rotation_white_std_deg: float = 0.06
    rotation_bias_std_deg: float = 0.08
    bias_time_constant: float = 1.5
    # model "independent"
    position_std: float = 0.002
    rotation_std_deg: float = 1.0


_LIMITS: dict[str, tuple[float, float]] = {
    # key: (lowest, highest) allowed; the upper bounds only catch unit mistakes (mm for m)
    "position_white_std": (0.0, 0.05),
    "position_bias_std": (0.0, 0.05),
    "rotation_white_std_deg": (0.0, 20.0),
    "rotation_bias_std_deg": (0.0, 20.0),
    "bias_time_constant": (0.0, 3600.0),
    "position_std": (0.0, 0.05),
    "rotation_std_deg": (0.0, 20.0),
}


def noise_from_dict(d: Any, where: str = "noise") -> NoiseConfig:
    """Validate a world file's ``noise`` mapping; missing keys take :class:`NoiseConfig`'s defaults.

    Raises :class:`ValidationError` in one line for an unknown key, an unknown model, a
    value that is not a finite number, one outside its range (standard deviations
    ``>= 0`` and at most 5 cm / 20 degrees, ``0 < bias_time_constant <= 3600`` s), or
    ``position_std`` / ``rotation_std_deg`` without ``model: independent`` (an older world
    file, whose noise would otherwise be silently ignored; the default world file does
    not name them).
    """
    if not isinstance(d, dict):
        raise ValidationError(f"world: '{where}' must be a mapping")
    known = [f.name for f in fields(NoiseConfig)]
    unknown = sorted(str(k) for k in d if k not in known)
    if unknown:
        raise ValidationError(f"world: {where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")
    model = d.get("model", NoiseConfig.model)
    if model not in NOISE_MODELS:
        raise ValidationError(f"world: {where}.model must be one of {', '.join(NOISE_MODELS)}, got {model!r}")
    values: dict[str, float] = {}
    for key, (lo, hi) in _LIMITS.items():
        if key not in d:
            continue
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValidationError(f"world: {where}.{key} must be a finite number, got {v!r}")
        strict = key == "bias_time_constant"
        if v < lo or (strict and v == lo) or v > hi:
            low = f"> {lo:g}" if strict else f">= {lo:g}"
            raise ValidationError(f"world: {where}.{key} must be {low} and <= {hi:g}, got {v}")
        values[key] = float(v)
    stray = [k for k in ("position_std", "rotation_std_deg") if k in d and model != "independent"]
    if stray:
        # an older world file: these were the (only) noise settings before the tracker model
        raise ValidationError(
            f"world: {where}.{stray[0]} applies to {where}.model 'independent' only (model is '{model}'); "
            f"add 'model: independent' to keep the old per-frame noise"
        )
    return NoiseConfig(model=str(model), **values)


def gauss_markov(
    stamps: FloatArray, std: float, tau: float, rng: np.random.Generator, dims: int = 3
) -> FloatArray:
    """A stationary first-order Gauss-Markov process sampled at ``stamps`` (N,): (N, dims).

    Standard deviation ``std`` per dimension and time constant ``tau`` (s); consecutive
    samples ``dt`` apart correlate by ``exp(-dt / tau)``.  Always draws ``N * dims``
    standard normals from ``rng``.
    """
    t = np.asarray(stamps, dtype=np.float64)
    xi = rng.standard_normal((t.shape[0], dims))
    out = np.empty_like(xi)
    if t.shape[0] == 0:
        return out
    a = np.exp(-np.diff(t) / tau)
    s = np.sqrt(1.0 - a * a)
    out[0] = xi[0]
    for k in range(1, t.shape[0]):
        out[k] = a[k - 1] * out[k - 1] + s[k - 1] * xi[k]
    return out * std


def pose_errors(
    stamps: FloatArray, cfg: NoiseConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Observation errors ``(e_p (N, 3) m, e_r (N, 3) rad rotation vectors)`` at ``stamps`` (N,) s.

    Table-frame axes.  ``tracker`` draws ``12 N`` standard normals (position bias, position
    white, rotation bias, rotation white, in this order), ``independent`` ``6 N``, ``none``
    nothing.
    """
    t = np.asarray(stamps, dtype=np.float64)
    n = t.shape[0]
    if cfg.model == "none":
        return np.zeros((n, 3)), np.zeros((n, 3))
    if cfg.model == "independent":
        ep = rng.standard_normal((n, 3)) * cfg.position_std
        er = rng.standard_normal((n, 3)) * math.radians(cfg.rotation_std_deg)
        return ep, er
    if cfg.model != "tracker":
        raise ValidationError(f"noise.model must be one of {', '.join(NOISE_MODELS)}, got {cfg.model!r}")
    tau = cfg.bias_time_constant
    ep = gauss_markov(t, cfg.position_bias_std, tau, rng)
    ep = ep + rng.standard_normal((n, 3)) * cfg.position_white_std
    er = gauss_markov(t, math.radians(cfg.rotation_bias_std_deg), tau, rng)
    er = er + rng.standard_normal((n, 3)) * math.radians(cfg.rotation_white_std_deg)
    return ep, er


def observe(
    stamps: FloatArray,
    pos: FloatArray,
    quat: FloatArray,
    cfg: NoiseConfig,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """Observed object poses of one trial: exact poses plus the tracker's errors.

    Parameters
    ----------
    stamps : (N,) seconds, increasing.
    pos : (N, 3) exact positions, table frame, metres.
    quat : (N, 4) exact unit quaternions (x, y, z, w), table frame.
    cfg : the world's noise model.
    rng : the trial's generator (draws as :func:`pose_errors`).

    Returns
    -------
    pos (N, 3) ``pos + e_p`` and quat (N, 4) ``exp(e_r) * quat`` (new arrays).
    """
    p = np.asarray(pos, dtype=np.float64)
    q = np.asarray(quat, dtype=np.float64)
    ep, er = pose_errors(stamps, cfg, rng)
    if cfg.model == "none":
        return p.copy(), q.copy()
    return p + ep, (Rotation.from_rotvec(er) * Rotation.from_quat(q)).as_quat()
