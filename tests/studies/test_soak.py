"""The soak study runs, is reproducible from its seed, and reports what it checks."""

from constrained_servo.studies.soak import Episode, draw, misbehaved, report, run_episode


def test_episode_is_a_function_of_its_seed():
    a, b = draw(Episode(3, 7, 20)), draw(Episode(3, 7, 20))
    a.pop("rng"), b.pop("rng")
    assert a == b
    c = draw(Episode(3, 8, 20))
    c.pop("rng")
    assert c != a


def test_a_short_run_reports_the_acceptance_figures():
    results = [run_episode(Episode(0, i, 12)) for i in range(3)]
    for r in results:
        assert r["cycles"] > 0 or r["project_error"]
        assert not r["foreign"], r["foreign"]
        assert misbehaved(r) == []
    text = report(results, "serial", 1.0, 12)
    for needle in ("NaN commands", "limit crossings", "p99.9", "locked at zero", "Per law x fault"):
        assert needle in text
