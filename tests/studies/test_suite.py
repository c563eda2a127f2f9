"""``study all`` on its smallest sizes: index, self-contained HTML, computed verdicts."""

from __future__ import annotations

import pytest

from constrained_servo import InvalidInputError
from constrained_servo.studies import run_study
from constrained_servo.studies.framework import VERDICTS
from constrained_servo.studies.verdicts import NOT_RUN


def test_study_all_writes_an_index_and_a_self_contained_report(tmp_path):
    out = tmp_path / "all"
    assert (
        run_study(
            "all",
            [
                "--quick",
                "--out",
                str(out),
                "--no-progress",
                "--workers",
                "1",
                "--only",
                "under-constrained",
                "latency",
            ],
        )
        == 0
    )
    index = (out / "index.md").read_text()
    html = (out / "report.html").read_text()
    assert (out / "latency" / "summary.json").exists()
    assert (out / "under_constrained" / "summary.json").exists()
    assert "data:image/png;base64," in html and 'src="latency_' not in html
    rows = [line for line in index.splitlines() if line.startswith("| ") and "|" in line[2:]]
    claim_rows = [r for r in rows if "(quick) |" in r]
    # a quick run judges, marks every verdict quick, and says so at the top
    assert claim_rows and "Quick run" in index.splitlines()[2]
    assert all(any(f"| {v} (quick) |" in r for v in VERDICTS) for r in claim_rows)
    latency = [r for r in claim_rows if r.startswith("| latency |")]
    assert latency and all(int(r.split(" | ")[6]) >= 1 for r in latency)  # with its n
    # images: a row, listed as not run, and "not run" is not "not testable"
    assert f"| {NOT_RUN} |" in next(r for r in rows if r.startswith("| images |"))
    assert "`images`" in index


def test_study_all_rejects_bad_input_before_running(tmp_path):
    with pytest.raises(InvalidInputError, match="unknown study"):
        run_study("all", ["--only", "nope", "--out", str(tmp_path / "a")])
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(InvalidInputError, match="is a file"):
        run_study("all", ["--out", str(f)])
    with pytest.raises(InvalidInputError, match="unknown study"):
        run_study("nope", [])


def _cvs_and_cal(d_cvs=7.7e-9, d_cal=(8.5e-4, 9e-4)):
    cvs = {
        "study": "constrained-vs-stacked",
        "noise_px": 0.05,
        "variants": {"paper (noise)": {"max_abs_difference_m": d_cvs, "mean_gj_ratio": 3e-4}},
        "claims": [{"claim": "c = s", "verdict": "reproduced", "evidence": "TOST", "n": 99}],
    }
    f = [
        {"level": 8.0, "constrained_minus_stacked_abs_m": d_cal[0], "gj_ratio": 0.03},
        {"level": 15.0, "constrained_minus_stacked_abs_m": d_cal[1], "gj_ratio": 0.02},
        {"level": 200.0, "constrained_minus_stacked_abs_m": 1e-5, "gj_ratio": 8e-4},
    ]
    cal = {"study": "calibration", "kinds": {"fundamental": {"goals": {"taught": f}}}, "claims": []}
    return {"constrained-vs-stacked": cvs, "calibration": cal}


def test_the_reconciling_sentence_is_computed_from_both_summaries():
    from constrained_servo.studies.suite import reconcile_sentence

    s = reconcile_sentence(_cvs_and_cal())
    assert "at most 7.7e-06 mm" in s and "0.85-0.9 mm" in s and "8-15 correspondences" in s
    assert "exact model Jacobian" in s and "not consistent" in s
    assert reconcile_sentence({"calibration": _cvs_and_cal()["calibration"]}) == ""


def test_constrained_vs_stacked_claims_come_from_its_hook_with_n():
    from constrained_servo.studies.suite import collect_claims

    rows = [c for n, c in collect_claims(_cvs_and_cal()) if n == "constrained-vs-stacked"]
    assert [(c.claim, c.n) for c in rows] == [("c = s", 99)]  # no second, hard-coded row
    images = [c for n, c in collect_claims({}) if n == "images"]
    assert images[0].verdict == NOT_RUN and images[0].n is None


def test_mono_vs_stereo_and_smoothness_claims_come_from_their_summaries():
    from constrained_servo.studies.suite import _headline, collect_claims

    c = {"claim": "x", "verdict": "check", "evidence": "e", "n": 7}
    summaries = {
        "mono-vs-stereo": {"study": "mono-vs-stereo", "claims": [c]},
        "smoothness": {"study": "smoothness", "claims": [dict(c, claim="y")]},
    }
    got = [(n, k.claim, k.n) for n, k in collect_claims(summaries) if n != "images"]
    assert got == [("mono-vs-stereo", "x", 7), ("smoothness", "y", 7)]
    assert _headline({"study": "nope", "claims": [c]}) == "check"


def test_the_verdict_rules_under_the_index_name_every_verdict():
    from constrained_servo.studies.suite import VERDICT_RULES

    assert all(f"*{v}*" in VERDICT_RULES for v in VERDICTS)
    assert "magnitude contradicted" in VERDICTS


def test_a_failing_study_is_named_not_run_and_the_others_still_run(tmp_path, monkeypatch):
    import json

    from constrained_servo.studies import suite

    ran = []

    def fake(name, argv):
        ran.append(name)
        if name == "latency":
            raise TypeError("compute() got an unexpected keyword argument 'now'")
        out = tmp_path / "all" / name.replace("-", "_")
        out.mkdir(parents=True, exist_ok=True)
        claim = {"claim": "ranks", "verdict": "check", "evidence": "e", "n": 30, "kind": "check"}
        (out / "summary.json").write_text(json.dumps({"study": name, "claims": [claim]}))
        (out / "report.md").write_text("# u\n")
        return 0

    monkeypatch.setattr(suite, "run_study", fake)
    argv = ["--out", str(tmp_path / "all"), "--only", "latency", "under-constrained"]
    assert suite.main(argv + ["--no-progress"]) == 1
    assert ran == ["latency", "under-constrained"]
    index = (tmp_path / "all" / "index.md").read_text()
    assert "not run (failed: TypeError: compute() got an unexpected keyword" in index
    assert "| under-constrained | ranks |" in index
