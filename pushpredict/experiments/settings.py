"""A predictor variant's settings in an experiment, and making its predictor from them.

Owned here: which settings each variant gets, by its predictor's family (the profile's dicts
named in :data:`~pushpredict.experiments.spec.FAMILY_PROFILE_SETTINGS`, the kernel variants'
bandwidth mode and contact term, the model-selection results), and :func:`make`, which passes
them to :func:`~pushpredict_core.predictors.base.make_predictor` unfiltered, so a setting the
predictor does not have raises instead of doing nothing.
"""

from __future__ import annotations

from typing import Any

from pushpredict.experiments.spec import FAMILY_PROFILE_SETTINGS, Profile, Variant
from pushpredict_core.predictors.base import Predictor, get_predictor_class, make_predictor


def variant_settings(
    v: Variant, prof: Profile, selection: dict[str, Any], train_key: str | None = None
) -> dict[str, Any]:
    """Settings of a predictor variant: the profile's for its family, then the model-selection result.

    Kernel variants of the paper get the rule-of-thumb bandwidths and no contact term; the
    LB+C variants and the hybrid (a kernel learner on the residuals of the tuned engine) the
    bandwidth multipliers chosen for their kind of training pushes
    (``selection["<label>@<train_key>"]``), or, where none were chosen, a search inside the fit.
    The keys (and their order, which the cell files keep) are those the experiments have always
    given, so cell ids do not change.
    """
    family = v.family
    s: dict[str, Any] = {}
    if v.param is not None:
        s["param"] = v.param
    for name in FAMILY_PROFILE_SETTINGS[family]:
        s.update(getattr(prof, name))
    if family == "hybrid" or (family == "kernel" and v.mode != "paper"):
        s.update(bandwidths="learned", contact_constraint=True, selection_budget=prof.selection_budget)
        scales = selection.get(f"{v.label}@{train_key}") if train_key else None
        if scales is not None:
            s["bandwidth_scales"] = scales
    elif family == "kernel":
        s.update(bandwidths="rule-of-thumb", contact_constraint=False)
    s.update(selection.get(v.label, {}))
    return s


def accepts(v: Variant, setting: str) -> bool:
    """Whether the variant's predictor has the setting ``setting``."""
    return setting in get_predictor_class(v.name).setting_names()


def make(v: Variant, settings: dict[str, Any]) -> Predictor:
    """The variant's predictor with ``settings``; a setting it does not have raises ValidationError."""
    return make_predictor(v.name, **settings)
