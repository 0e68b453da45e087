"""The predictor registry: entry-point registration and capabilities as class attributes."""

from __future__ import annotations

import pytest

from pushpredict_core.errors import ValidationError
from pushpredict_core.predictors import base
from pushpredict_core.predictors.base import FAMILIES, Predictor, available_predictors, get_predictor_class


def test_entry_points_register_lwpr_physics_and_hybrid() -> None:
    mods = base.entry_point_modules()
    assert mods == {
        "lwpr": "pushpredict_core.predictors.lwpr",
        "physics": "rig_sim.predictor",
        "hybrid": "rig_sim.hybrid",
    }
    names = set(available_predictors())
    assert {"LWPR-G", "LWPR-GA", "LWPR-GAE", "physics", "HYBRID-KDEF-GA"} <= names
    assert {"KDEF-G", "KDEF-GA", "KDEF-GAE", "KDE-GA", "KDE-GAE", "static", "attached"} <= names


def test_capabilities_of_every_registered_predictor() -> None:
    expected = {
        "KDEF-G": "kernel",
        "KDEF-GA": "kernel",
        "KDEF-GAE": "kernel",
        "KDE-GA": "kernel",
        "KDE-GAE": "kernel",
        "LWPR-G": "lwpr",
        "LWPR-GA": "lwpr",
        "LWPR-GAE": "lwpr",
        "physics": "engine",
        "HYBRID-KDEF-GA": "hybrid",
        "static": "baseline",
        "attached": "baseline",
    }
    for name in available_predictors():
        cls = get_predictor_class(name)
        assert cls.family in FAMILIES
        assert cls.family == expected[name], name
        assert cls.samples == callable(getattr(cls, "sample_step", None)), name
        assert cls.learned == (cls.family in ("kernel", "lwpr", "hybrid")), name


def test_a_missing_dependency_is_named_on_lookup(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(base, "entry_point_modules", lambda: {"ghost": "no_such_module_for_pushpredict"})
    monkeypatch.setattr(base, "_UNAVAILABLE", {})
    monkeypatch.setattr(base, "_loaded", False)
    assert "KDEF-GA" in available_predictors()  # the rest still loads
    with pytest.raises(ValidationError, match=r"not loaded: ghost \(module no_such_module_for_pushpredict needs"):
        get_predictor_class("GHOST")


def test_registration_rejects_inconsistent_capabilities() -> None:
    class BadFamily(Predictor):
        name = "bad-family"
        family = "oracle"

    class ClaimsSampling(Predictor):
        name = "claims-sampling"
        samples = True

    for cls in (BadFamily, ClaimsSampling):
        with pytest.raises(ValidationError):
            base.register(cls)
        assert cls.name not in base._REGISTRY
