"""How a run ended, and the statistics of the reached runs beside those of all runs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from constrained_servo.studies.trials import (
    OUTCOMES,
    outcome_cell,
    outcome_fractions,
    outcome_of_run,
    proportion,
)


@pytest.mark.parametrize(
    ("reached", "stalled", "converged", "kind"),
    [
        (True, True, True, "reached"),  # at the goal, whatever else is said
        (False, True, True, "stalled"),
        (False, False, True, "settled elsewhere"),
        (False, False, False, "unsettled"),
    ],
)
def test_outcome_of_run_decides_in_order(reached, stalled, converged, kind):
    run = SimpleNamespace(reached=reached, stalled=stalled, converged=converged)
    assert outcome_of_run(run) == kind


def test_outcome_fractions_keep_the_reached_runs_apart():
    kinds = ["reached", "reached", "stalled", "unsettled", "reached"]
    errors = [0.001, 0.003, 0.030, 0.050, 0.002]
    d = outcome_fractions(kinds, errors, seed=0)
    assert d["n"] == 5 and d["reached"] == pytest.approx(0.6) and d["stalled"] == 0.2
    assert d["settled_elsewhere"] == 0.0 and d["unsettled"] == pytest.approx(0.2)
    assert sum(d[k.replace(" ", "_")] for k in OUTCOMES) == pytest.approx(1.0)
    assert d["all_runs"]["mean_3d_error_m"] == pytest.approx(np.mean(errors))
    assert d["reached_runs"]["mean_3d_error_m"] == pytest.approx(0.002)
    assert d["reached_runs"]["n"] == 3
    lo, hi = d["reached_ci95"]
    assert 0.0 < lo < 0.6 < hi < 1.0  # a Wilson interval, not a clamp at the estimate
    assert outcome_cell(d).startswith("60 / 20 / 0 / 20 %; reached 2 [")


def test_proportion_is_the_wilson_interval():
    iv = proportion(10, 20)  # textbook: 0.5 (0.299, 0.701)
    assert iv.value == 0.5 and iv.low == pytest.approx(0.2993, abs=1e-4)
    assert iv.high == pytest.approx(0.7007, abs=1e-4)


def test_outcome_fractions_at_the_extremes_contain_their_estimate():
    """All runs reached (or none): the old Wilson bounds 1.39e-17 and 0.9999999999999999
    excluded the estimate in about 200 ``*_ci95`` entries of ``study all``."""
    for n in range(1, 120):
        none, every = proportion(0, n), proportion(n, n)
        assert none.low == 0.0 and none.contains_value
        assert every.high == 1.0 and every.contains_value
    d = outcome_fractions(["reached"] * 99, [0.001] * 99, seed=0)
    for k in OUTCOMES:
        key = k.replace(" ", "_")
        lo, hi = d[f"{key}_ci95"]
        assert 0.0 <= lo <= d[key] <= hi <= 1.0


def test_one_outcome_vocabulary_and_stop_statuses():
    import json

    from constrained_servo.laws.output import ControlStatus
    from constrained_servo.studies import basins, images
    from constrained_servo.studies.outcomes import Outcome, classify

    assert OUTCOMES == images.OUTCOMES  # the images study says "settled elsewhere" too
    assert set(basins.OUTCOMES) - set(OUTCOMES) == {Outcome.LEFT_IMAGE, Outcome.SINGULAR}
    assert classify(False, False, True) == "settled elsewhere" == Outcome.SETTLED_ELSEWHERE
    assert json.dumps({Outcome.SETTLED_ELSEWHERE: Outcome.REACHED}) == (
        '{"settled elsewhere": "reached"}'
    )
    assert Outcome.SETTLED_ELSEWHERE.key == "settled_elsewhere"
    stops = {s for s in ControlStatus if s.is_stop}
    assert stops == {s for s in ControlStatus if s.value.startswith("stopped-")}
    assert ControlStatus.STOPPED_DESYNC in stops and not ControlStatus.STALLED.is_stop
