"""`best`, `beats` and `verdict` (pipeline/evaluation/scoring.py) on hand-made figures: the one
place that decides what beats what, checked apart from the end-to-end score."""

from __future__ import annotations

import math

import pytest

from pipeline.evaluation.scoring import beats, best, verdict
from pipeline.records import Causality, MethodKind, MethodResult

NAN = math.nan


def _result(rmse_m: float, lo_m: float, hi_m: float, kind: MethodKind = MethodKind.learned, *, causal: bool = False,
            estimator_causal: bool = False, velocity: tuple[float, float, float] | None = None,
            median_m: float | None = None, anchor: str | None = None) -> MethodResult:
    """A method's pooled figures: position RMSE and its interval; velocity the same unless given."""
    vel, vel_lo, vel_hi = velocity or (rmse_m, lo_m, hi_m)
    return MethodResult(position_rmse_m=rmse_m, position_rmse_ci95_lo_m=lo_m, position_rmse_ci95_hi_m=hi_m,
                        velocity_rmse_mps=vel, velocity_rmse_ci95_lo_mps=vel_lo, velocity_rmse_ci95_hi_mps=vel_hi,
                        position_median_m=rmse_m if median_m is None else median_m, position_p90_m=rmse_m,
                        position_p95_m=rmse_m, track_loss_share=0.0, pose_mse_m2=rmse_m**2, gospa_m=rmse_m,
                        gospa_ci95_lo_m=lo_m, gospa_ci95_hi_m=hi_m, wrong_object_s=0.0, wrong_object_share=0.0,
                        scored_s=10.0, frames=100,
                        velocity_frames=100, kind=kind, causal=causal, estimator_causal=estimator_causal or causal,
                        velocity_source="state", description="", anchor=anchor)


def _sanity(rmse_m: float, lo_m: float, hi_m: float, **kw) -> MethodResult:
    return _result(rmse_m, lo_m, hi_m, MethodKind.sanity, **kw)


def test_beats_needs_the_whole_interval_below_the_other():
    low, high = _result(1.0, 0.8, 1.2), _result(2.0, 1.5, 2.5)
    assert beats(low, high) and not beats(high, low)


def test_overlapping_or_touching_intervals_beat_neither_way():
    a, b = _result(1.0, 0.8, 1.6), _result(2.0, 1.5, 2.5)  # overlap on [1.5, 1.6]
    assert not beats(a, b) and not beats(b, a)
    touching = _result(1.0, 0.8, 1.5)  # its upper end is the other's lower end
    assert not beats(touching, b)


def test_beats_on_velocity_reads_the_velocity_interval_only():
    a = _result(3.0, 2.9, 3.1, velocity=(0.5, 0.4, 0.6))
    b = _result(1.0, 0.9, 1.1, velocity=(2.0, 1.8, 2.2))
    assert beats(a, b, velocity=True) and not beats(a, b)
    assert beats(b, a) and not beats(b, a, velocity=True)


def test_a_nan_interval_neither_beats_nor_is_beaten():
    unknown, known = _result(NAN, NAN, NAN), _result(1.0, 0.9, 1.1)
    assert not beats(unknown, known) and not beats(known, unknown)


def test_best_is_the_lowest_rmse_of_the_kind_in_the_family():
    results = {"offline_good": _result(0.5, 0.4, 0.6), "causal_good": _result(0.7, 0.6, 0.8, estimator_causal=True),
               "live": _result(0.9, 0.8, 1.0, causal=True), "baseline": _result(0.1, 0.0, 0.2, MethodKind.baseline),
               "constant": _sanity(0.05, 0.0, 0.1, causal=True)}
    assert best(results, MethodKind.learned, Causality.no) == "offline_good"
    assert best(results, MethodKind.learned, Causality.estimator) == "causal_good"  # live methods are in it too
    assert best(results, MethodKind.learned, Causality.yes) == "live"
    assert best(results, MethodKind.baseline, Causality.no) == "baseline"
    assert best(results, MethodKind.sanity, Causality.yes) == "constant"


def test_best_of_a_tie_is_the_first_listed():
    results = {"b": _result(1.0, 0.9, 1.1), "a": _result(1.0, 0.8, 1.2)}
    assert best(results, MethodKind.learned, Causality.no) == "b"
    assert best(dict(reversed(results.items())), MethodKind.learned, Causality.no) == "a"


def test_a_nan_rmse_is_never_best_where_a_number_exists():
    results = {"no_frames": _result(NAN, NAN, NAN), "scored": _result(3.0, 2.0, 4.0)}
    assert best(results, MethodKind.learned, Causality.no) == "scored"
    assert best({"no_frames": results["no_frames"]}, MethodKind.learned, Causality.no) == "no_frames"
    v = verdict({"empty": _sanity(NAN, NAN, NAN, causal=True), "constant": _sanity(2.0, 1.9, 2.1, causal=True),
                 "network": _result(1.0, 0.9, 1.1)})
    assert v.best_sanity_position == v.best_sanity_velocity == "constant" and v.beat_sanity_position == ["network"]


def test_best_of_an_empty_family_is_the_fallback():
    results = {"offline": _result(1.0, 0.9, 1.1)}
    assert best(results, MethodKind.learned, Causality.yes) is None
    assert best(results, MethodKind.baseline, Causality.no, fallback="constant") == "constant"


def test_a_sanity_row_that_is_best_is_beaten_by_nothing_and_named_best():
    results = {"constant": _sanity(5.0, 4.0, 6.0, causal=True), "hold_last": _sanity(0.5, 0.4, 0.6, causal=True),
               "network": _result(1.0, 0.9, 1.1), "kalman": _result(0.8, 0.7, 0.9, MethodKind.baseline,
                                                                     estimator_causal=True)}
    v = verdict(results)
    assert v.best_sanity_position == v.best_sanity_velocity == "hold_last"
    assert v.beat_sanity_position == [] and v.beat_sanity_velocity == []
    assert v.not_beating_sanity_position == ["network", "kalman"]  # every learned and baseline method, in order
    assert best(results, MethodKind.sanity, Causality.no) is None  # a live row is not offline
    assert best(results, MethodKind.sanity, Causality.estimator) == "hold_last"


def test_verdict_judges_each_label_against_sanity_rows_that_look_no_further_ahead():
    results = {"live_sanity": _sanity(3.0, 2.8, 3.2, causal=True),
               "offline_sanity": _sanity(1.0, 0.9, 1.1),  # looks ahead: only offline methods face it
               "tracker": _result(2.0, 1.8, 2.2, estimator_causal=True),
               "smoother": _result(1.5, 1.4, 1.6)}
    v = verdict(results)
    assert v.best_sanity_position == "offline_sanity" and v.beat_sanity_position == []
    estimator = v.by_causality[Causality.estimator.value]
    assert estimator.best_sanity_position == "live_sanity" and estimator.beat_sanity_position == ["tracker"]
    offline = v.by_causality[Causality.no.value]
    assert offline.best_sanity_position == "offline_sanity" and offline.not_beating_sanity_position == ["smoother"]
    assert Causality.yes.value not in v.by_causality  # no live method to judge


def test_verdict_ties_between_sanity_rows_name_the_first_listed():
    results = {"first": _sanity(1.0, 0.9, 1.1, causal=True), "second": _sanity(1.0, 0.5, 1.5, causal=True),
               "network": _result(0.5, 0.4, 0.6)}
    v = verdict(results)
    assert v.best_sanity_position == "first" and v.beat_sanity_position == ["network"]


def test_verdict_picks_position_and_velocity_sanity_rows_apart():
    results = {"still": _sanity(2.0, 1.9, 2.1, causal=True, velocity=(0.3, 0.2, 0.4)),
               "near": _sanity(1.0, 0.9, 1.1, causal=True, velocity=(3.0, 2.9, 3.1)),
               "network": _result(0.5, 0.4, 0.6, velocity=(1.0, 0.9, 1.1))}
    v = verdict(results)
    assert (v.best_sanity_position, v.best_sanity_velocity) == ("near", "still")
    assert v.beat_sanity_position == ["network"] and v.not_beating_sanity_velocity == ["network"]


def test_a_network_is_judged_against_its_own_anchor_when_it_is_scored():
    results = {"anchor:both": _sanity(1.0, 0.9, 1.1, median_m=0.8),
               "network:both": _result(0.5, 0.4, 0.6, median_m=0.9, anchor="anchor:both"),
               "orphan:both": _result(0.5, 0.4, 0.6, anchor="missing:both")}
    v = verdict(results)
    assert set(v.against_anchor) == {"network:both"}  # an anchor that was not scored judges nothing
    judged = v.against_anchor["network:both"]
    assert judged.anchor == "anchor:both" and judged.beats_position and not judged.lower_median


def test_a_table_of_sanity_rows_only_names_the_best_and_judges_nothing():
    v = verdict({"constant": _sanity(2.0, 1.9, 2.1, causal=True), "hold_last": _sanity(1.0, 0.9, 1.1, causal=True)})
    assert v.best_sanity_position == "hold_last" and v.beat_sanity_position == v.not_beating_sanity_position == []
    assert v.by_causality == {} and v.against_anchor == {}


def test_a_table_without_a_sanity_row_is_refused_by_name():
    """Without a sanity row there is nothing to judge a method against: an error, not a verdict."""
    with pytest.raises(ValueError, match="no sanity row"):
        verdict({"network": _result(1.0, 0.9, 1.1), "kalman": _result(2.0, 1.9, 2.1, MethodKind.baseline)})


def test_an_oracle_row_that_is_numerically_best_is_never_named_best_nor_judged():
    """The oracle reads the truth: shown beside the methods, never best, never a sanity row to beat,
    never in the verdict's lists."""
    results = {"constant": _sanity(3.0, 2.9, 3.1, causal=True),
               "oracle:smoother": _result(0.1, 0.05, 0.15, MethodKind.oracle),
               "oracle:tracker": _result(0.2, 0.1, 0.3, MethodKind.oracle, estimator_causal=True),
               "smoother": _result(1.0, 0.9, 1.1), "kalman": _result(2.0, 1.9, 2.1, MethodKind.baseline)}
    assert best(results, MethodKind.learned, Causality.no) == "smoother"
    assert best(results, MethodKind.baseline, Causality.no) == "kalman"
    assert best(results, MethodKind.oracle, Causality.no, fallback="constant") == "constant"
    v = verdict(results)
    assert v.best_sanity_position == "constant" and v.beat_sanity_position == ["smoother", "kalman"]
    assert v.not_beating_sanity_position == [] and v.against_anchor == {}
    judged = [n for family in (v, *v.by_causality.values())
              for n in (*family.beat_sanity_position, *family.not_beating_sanity_position,
                        family.best_sanity_position, family.best_sanity_velocity)]
    assert not any(n.startswith("oracle") for n in judged)
