"""Hypothesis verdicts from paired per-push comparisons (pushpredict.experiments.verdicts)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pushpredict.experiments.report import aggregate
from pushpredict.experiments.verdicts import markdown, paired, verdicts


def _cells(exp: str, errors: dict[str, np.ndarray], size: int = 10, folds: int = 5) -> list[dict]:
    """Cells of ``exp``: variant label -> per-push errors (folds x pushes per fold)."""
    out = []
    for label, e in errors.items():
        e = e.reshape(folds, -1)
        for f in range(folds):
            out.append({"experiment": exp, "label": label, "predictor": label.split()[0], "param": None,
                        "size": size, "fold": f, "error": None,
                        "per_push": [{"e_av_norm": float(x), "e_f_norm": float(x), "e_av": 0.0, "e_f": 0.0}
                                     for x in e[f]]})
    return out


def test_paired_difference_matches_a_direct_computation() -> None:
    rng = np.random.default_rng(3)
    base = rng.uniform(0.5, 1.0, 40)
    learner = base - 0.1 + rng.normal(0, 0.02, 40)
    cells = _cells("L2", {"KDEF-GA quat": learner, "physics": base})
    c = paired(cells, "KDEF-GA quat", "physics", 10)
    d = learner - base
    assert c["n"] == 40 and c["diff"] == pytest.approx(d.mean())
    assert c["se"] == pytest.approx(d.std(ddof=1) / math.sqrt(40))
    assert c["outcome"] == "better"
    # the same variant against itself: no difference
    same = paired(_cells("L2", {"a": base, "b": base.copy()}), "a", "b", 10)
    assert same["diff"] == 0.0 and same["outcome"] == "no significant difference"


def test_verdicts_follow_the_rules() -> None:
    rng = np.random.default_rng(5)
    x = rng.uniform(0.5, 1.0, 40)
    cells = {
        # the learner is better than physics in L1 and L2, worse in L3: H1 supported
        "L1": _cells("L1", {"KDEF-GA quat": x - 0.2, "physics": x, "static": x + 0.1}),
        "L2": _cells("L2", {"KDEF-GA quat": x - 0.2, "physics": x, "static": x + 0.1}),
        "L3": _cells("L3", {"KDEF-GA quat": x + 0.2, "physics": x, "static": x + 0.1}),
        # A: better than static but worse than physics: H2 not supported
        "A": _cells("A", {"KDE-GA quat": x, "physics": x - 0.3, "static": x + 0.2}),
    }
    summary = {e: aggregate(c) for e, c in cells.items()}
    v = verdicts(summary, cells)
    assert v["H1"]["supported"] and [v["H1"]["experiments"][e]["physics"]["outcome"] for e in ("L1", "L2", "L3")] == [
        "better", "better", "worse"]
    assert v["H1"]["experiments"]["L1"]["learner"] == "KDEF-GA quat"
    assert not v["H2"]["supported"] and v["H2"]["experiments"]["A"]["static"]["outcome"] == "better"
    assert "H3" not in v
    md = markdown(v)
    assert "**supported**" in md and "**not supported**" in md and "L3 (N = 10)" in md


def test_real_data_pairs_cells_of_equal_fold_and_size_by_plan_order() -> None:
    """R1: two objects whose folds share numbers and training sizes; no push is lost or mixed up."""
    cells = []
    truth = {}
    for obj in range(2):
        for f in range(3):
            for label, off in (("KDEF-GA quat", -0.3), ("static", 0.0)):
                e = 0.5 + 0.1 * obj + 0.01 * f + off
                truth.setdefault(label, []).append(e)
                cells.append({"experiment": "R1", "label": label, "predictor": label.split()[0], "param": None,
                              "size": 12, "fold": f, "error": None,
                              "per_push": [{"e_av_norm": e, "e_f_norm": e, "e_av": 0.0, "e_f": 0.0}]})
    v = verdicts({"R1": aggregate(cells, pool_sizes=True)}, {"R1": cells})
    c = v["R1"]["experiments"]["R1"]["static"]
    assert c["n"] == 6 and c["diff"] == pytest.approx(-0.3) and c["mean_b"] == pytest.approx(np.mean(truth["static"]))
    assert v["R1"]["supported"]


def test_real_data_rows_pool_every_training_size() -> None:
    """R1's folds train on different sizes: its table row and its best learner use all pushes.

    (Keyed by label alone, the table used to show only the last size's pushes, and the verdict
    could name a learner other than the table's best.)
    """
    cells = []
    errs: dict[str, list[float]] = {"KDE-GA quat": [], "KDE-GAE quat": []}
    for size, n_cells, ga, gae in ((12, 4, 0.30, 0.40), (20, 1, 0.50, 0.45)):
        for f in range(n_cells):
            for label, e in (("KDE-GA quat", ga), ("KDE-GAE quat", gae), ("static", 0.7)):
                v = e + 0.01 * f
                errs.setdefault(label, []).append(v)
                cells.append({"experiment": "R1", "label": label, "predictor": label.split()[0], "param": None,
                              "size": size, "fold": f, "error": None,
                              "per_push": [{"e_av_norm": v, "e_f_norm": v, "e_av": 0.0, "e_f": 0.0}]})
    rows = aggregate(cells, pool_sizes=True)
    by = {r["label"]: r for r in rows}
    assert len(rows) == 3 and by["KDE-GA quat"]["sizes"] == [12, 20] and by["KDE-GA quat"]["pushes"] == 5
    for label, r in by.items():
        assert r["E_av_norm"] == pytest.approx(np.mean(errs[label]))
    v = verdicts({"R1": rows}, {"R1": cells})
    assert v["R1"]["experiments"]["R1"]["learner"] == "KDE-GA quat"  # best pooled (0.36 vs 0.41), not at size 20
    assert v["R1"]["experiments"]["R1"]["static"]["n"] == 5


def test_leave_one_shape_out_counts_the_shapes_won_by_each_shapes_best_learner() -> None:
    """R2: per held-out shape, the best learner *on that shape* against static, paired; the verdict
    counts the shapes won by more than two standard errors (supported on 3 of 4)."""
    from pushpredict.experiments.report import aggregate_held_out

    rng = np.random.default_rng(11)
    # per shape: offsets of the two learners from static (negative: better); on "c" KDE-GA wins
    # although KDEF-GA is the best pooled, on "d" the best learner only ties
    offsets = {"a": (-0.2, 0.1), "b": (-0.2, 0.0), "c": (0.3, -0.2), "d": (0.0, 0.05)}
    cells = []
    for f, (shape, (kdef, kde)) in enumerate(offsets.items()):
        base = rng.uniform(0.6, 0.9, 8)
        for label, off in (("KDEF-GA quat", kdef), ("KDE-GA quat", kde), ("static", 0.0), ("attached", 0.5)):
            e = base + off + (rng.normal(0, 0.01, 8) if off else 0.0)
            cells.append({"experiment": "R2", "label": label, "predictor": label.split()[0], "param": None,
                          "size": 30 + f, "fold": f, "held_out": shape, "error": None,
                          "per_push": [{"e_av_norm": float(x), "e_f_norm": float(x), "e_av": 0.0, "e_f": 0.0}
                                       for x in e]})
    rows = aggregate_held_out(cells)
    assert len(rows) == 4 * 5  # four labels on each of four shapes, then pooled
    pooled = {r["label"]: r for r in rows if r["held_out"] == "all"}
    assert pooled["static"]["pushes"] == 32 and pooled["KDEF-GA quat"]["sizes"] == [30, 31, 32, 33]
    v = verdicts({"R2": rows}, {"R2": cells})["R2"]
    exps = v["experiments"]
    assert [exps[f"held out {s}"]["learner"] for s in "abcd"] == ["KDEF-GA quat", "KDEF-GA quat", "KDE-GA quat",
                                                                  "KDEF-GA quat"]
    assert [exps[f"held out {s}"]["static"]["outcome"] for s in "abcd"] == [
        "better", "better", "better", "no significant difference"]
    assert exps["held out c"]["static"]["n"] == 8 and exps["held out c"]["size"] == 32
    assert exps["held out c"]["static"]["diff"] == pytest.approx(-0.2, abs=0.02)
    assert v["wins"] == 3 and v["shapes"] == 4 and v["supported"]
    assert "better on 3 of 4 shapes" in markdown({"R2": v})
    # one more tie: 2 of 4 is not enough
    worse = [c if not (c["held_out"] == "c" and c["label"] == "KDE-GA quat") else
             {**c, "per_push": [{**p, "e_av_norm": p["e_av_norm"] + 0.2} for p in c["per_push"]]} for c in cells]
    v2 = verdicts({"R2": aggregate_held_out(worse)}, {"R2": worse})["R2"]
    assert v2["wins"] == 2 and not v2["supported"]


def test_info_table_keeps_the_lb_c_variant_apart_from_the_papers() -> None:
    """Both ``KDEF-GA quat`` and ``KDEF-GA quat LB+C`` are of level (KDEF, GA): the paper's fills the
    KDEF row, the LB+C variant gets a row of its own in the GA column."""
    from pushpredict.experiments.report import info_table
    from pushpredict.experiments.spec import build, profile

    cells = _cells("S2", {"KDEF-GA quat": np.full(4, 0.5), "KDEF-GA quat LB+C": np.full(4, 0.25),
                          "static": np.full(4, 0.75)}, folds=1)
    table = info_table(build("S2", profile("smoke")), aggregate(cells), "E_av_norm")
    lines = table.splitlines()
    (kdef,) = [ln for ln in lines if ln.startswith("| KDEF |")]
    assert kdef.split(" | ")[2].startswith("0.500±0.000 (paper ")  # the paper's own figure beside it
    assert "| KDEF-GA quat LB+C |  | 0.250±0.000 |  |" in lines
    assert "| static | | | 0.750±0.000 |" in lines


def test_hybrid_verdict_needs_physics_and_the_best_learner_beaten_in_two_of_three() -> None:
    rng = np.random.default_rng(11)
    x = rng.uniform(0.5, 1.0, 40)
    h = "HYBRID-KDEF-GA quat LB+C"

    def exp(name: str, hyb: np.ndarray) -> list[dict]:
        return _cells(name, {"KDEF-GA quat": x + 0.1, "KDEF-G quat": x + 0.05, h: hyb, "physics": x})

    cells = {"L1": exp("L1", x - 0.2), "L2": exp("L2", x - 0.2), "L3": exp("L3", x + 0.3)}
    v = verdicts({e: aggregate(c) for e, c in cells.items()}, cells)
    assert v["HYB"]["supported"]
    l1 = v["HYB"]["experiments"]["L1"]
    assert l1["hybrid"] == h and l1["learner"]["b"] == "KDEF-G quat"  # the best pure learner
    assert [v["HYB"]["experiments"][e]["physics"]["outcome"] for e in ("L1", "L2", "L3")] == [
        "better", "better", "worse"]
    assert v["H1"]["experiments"]["L1"]["learner"] == "KDEF-G quat"  # H1 never picks the hybrid
    cells["L2"] = exp("L2", x + 0.02)  # no better than physics now: one experiment of three left
    v = verdicts({e: aggregate(c) for e, c in cells.items()}, cells)
    assert not v["HYB"]["supported"]
    assert "(issue 19) the hybrid beats" in markdown(v)


def test_held_out_verdict_compares_with_static_and_with_physics_tuned_on_the_other_shapes() -> None:
    from pushpredict.experiments.verdicts import held_out_verdict

    rng = np.random.default_rng(11)
    x = rng.uniform(0.4, 0.8, 10)
    cells, rows = [], []
    # shape a: learner better than static and physics; b: better than static, worse than physics;
    # c: no better than static, equal to physics
    for shape, (learn, phys) in {"a": (x - 0.2, x), "b": (x - 0.2, x - 0.35), "c": (x + 0.3, x + 0.3)}.items():
        mine = _cells("R2", {"KDEF-GA quat": learn, "physics": phys, "static": x + 0.2}, size=30, folds=1)
        for c in mine:
            c["held_out"] = shape
        cells += mine
        rows += [{**r, "held_out": shape} for r in aggregate(mine, pool_sizes=True)]
    v = held_out_verdict(rows, cells)
    out = {k: (e["static"]["outcome"], e["physics"]["outcome"]) for k, e in v["experiments"].items()}
    assert out == {"held out a": ("better", "better"), "held out b": ("better", "worse"),
                   "held out c": ("worse", "no significant difference")}
    assert v["wins"] == 2 and v["supported"]  # 2 of 3 shapes: all but one
    assert v["physics_wins"] == 1 and v["physics_losses"] == 1
    assert "against physics tuned on the other shapes: better on 1, worse on 1" in markdown({"R2": v})
