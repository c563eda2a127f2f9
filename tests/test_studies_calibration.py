"""The calibration study on tiny sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from constrained_servo import InvalidInputError
from constrained_servo.studies import run_study
from constrained_servo.studies.calibration import believed_rig
from constrained_servo.studies.common import robot
from constrained_servo.studies.mono_vs_stereo import DEFAULT_GEOMETRY
from constrained_servo.studies.rigs import generate_rigs


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal")
    assert run_study("calibration", ["--quick", "--out", str(out),
                                     "--workers", "1", "--no-progress", "--force"]) == 0
    return json.loads((out / "summary.json").read_text())


def test_every_statistic_has_an_interval_containing_it(summary):
    for kind in summary["kinds"].values():
        for pts in kind["goals"].values():
            for p in pts:
                for key in ("ratio_mono_over_stereo", "gj_ratio"):
                    lo, hi = p[key + "_ci95"]
                    assert lo <= p[key] <= hi
                for law in p["laws"].values():
                    lo, hi = law["error_3d_m_mean_ci95"]
                    assert lo <= law["error_3d_m_mean"] <= hi


def test_3d_error_grows_with_the_focal_error_for_a_modelled_goal(summary):
    pts = summary["kinds"]["focal"]["goals"]["modelled"]
    small, large = pts[0]["laws"]["stereo"], pts[-1]["laws"]["stereo"]
    assert pts[0]["level"] < pts[-1]["level"]
    assert large["error_3d_m_mean"] > 2 * small["error_3d_m_mean"]


def test_exact_rig_laws_coincide_and_estimated_f_separates_them(summary):
    assert summary["exact"]["gj_ratio"] < 1e-12
    f = summary["kinds"]["fundamental"]["goals"]["taught"]
    assert all(p["gj_ratio"] > 1e-6 for p in f)
    # more correspondences, a better F: G J shrinks
    assert f[-1]["gj_ratio"] < f[0]["gj_ratio"]


def test_believed_rig_has_the_asked_focal_error():
    rig = generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0].rig
    wrong = believed_rig(rig, "focal", 5.0, np.random.default_rng(0), np.zeros(3), 0.5)
    for a, b in ((rig.left, wrong.left), (rig.right, wrong.right)):
        assert np.isclose(abs(b.K[0, 0] / a.K[0, 0] - 1), 0.05)
        assert np.allclose(a.world_T_camera, b.world_T_camera)


def test_estimated_f_is_close_to_the_true_one_with_many_points():
    rig = generate_rigs(robot("panda"), 1, 0, DEFAULT_GEOMETRY)[0].rig
    est = believed_rig(
        rig, "fundamental", 200, np.random.default_rng(1), np.array([0.5, 0, 0.4]), 0.1
    )
    F, Fe = rig.F, est.F
    assert min(np.linalg.norm(F - Fe), np.linalg.norm(F + Fe)) < 0.05


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--goal-noise", "-1"], ["--steps", "x"],
                                  ["--positions", "0"], ["--workers", "0"]])
def test_bad_options_fail_before_any_trial(argv, tmp_path):
    with pytest.raises(InvalidInputError):
        run_study("calibration", [*argv, "--out", str(tmp_path / "o"), "--no-progress"])
    assert not (tmp_path / "o" / "summary.json").exists()


def test_output_folder_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InvalidInputError, match="is a file"):
        run_study("calibration", ["--quick", "--out", str(f)])
