"""Trials run the same on a Dask cluster (loopback LocalCluster) as serially, and in a process
pool."""

from __future__ import annotations

import json
import operator

import pytest

from constrained_servo import InvalidInputError
from constrained_servo.studies import run_study
from constrained_servo.studies.parallel import TrialRunner

distributed = pytest.importorskip("distributed")

ARGS = ["--positions", "3", "--seed", "4", "--no-sweep", "--no-progress", "--steps", "40"]


def _errors(out):
    s = json.loads((out / "summary.json").read_text())
    return {k: v["errors_3d_m"] for k, v in s["laws"].items()}, s


def test_a_small_study_on_a_local_dask_cluster_matches_the_serial_run(tmp_path):
    serial_out, dask_out = tmp_path / "serial", tmp_path / "dask"
    assert run_study("mono-vs-stereo", [*ARGS, "--workers", "1", "--out", str(serial_out)]) == 0
    cluster = distributed.LocalCluster(
        host="127.0.0.1",
        n_workers=1,
        threads_per_worker=2,
        processes=False,
        protocol="tcp://",
        dashboard_address=None,
    )
    try:
        assert (
            run_study(
                "mono-vs-stereo",
                [*ARGS, "--scheduler", cluster.scheduler_address, "--out", str(dask_out)],
            )
            == 0
        )
    finally:
        cluster.close()
    serial, _ = _errors(serial_out)
    on_dask, s = _errors(dask_out)
    assert s["executor"].startswith("Dask cluster at tcp://127.0.0.1")
    assert on_dask == serial  # same seeds, same trials, bit for bit


def test_process_pool_keeps_the_order_of_the_tasks():
    with TrialRunner(workers=2, progress=False) as run:
        assert run.map(operator.neg, list(range(7))) == [-x for x in range(7)]


def test_runner_rejects_zero_workers():
    with pytest.raises(InvalidInputError):
        TrialRunner(workers=0)


def test_the_calibration_sweep_gives_the_same_numbers_on_dask_as_in_the_local_pool(tmp_path):
    args = ["--quick", "--positions", "2", "--steps", "30", "--seed", "5", "--no-progress"]
    pool_out, dask_out = tmp_path / "pool", tmp_path / "dask"
    assert run_study("calibration", [*args, "--workers", "2", "--out", str(pool_out)]) == 0
    cluster = distributed.LocalCluster(
        host="127.0.0.1",
        n_workers=1,
        threads_per_worker=2,
        processes=False,
        protocol="tcp://",
        dashboard_address=None,
    )
    try:
        assert (
            run_study(
                "calibration",
                [*args, "--scheduler", cluster.scheduler_address, "--out", str(dask_out)],
            )
            == 0
        )
    finally:
        cluster.close()
    pool = json.loads((pool_out / "summary.json").read_text())
    on_dask = json.loads((dask_out / "summary.json").read_text())
    assert on_dask["executor"].startswith("Dask cluster at tcp://127.0.0.1")
    assert pool["executor"].startswith("local process pool")
    assert on_dask["kinds"] == pool["kinds"] and on_dask["exact"] == pool["exact"]
    assert on_dask["pipeline"] == pool["pipeline"] and on_dask["basins"] == pool["basins"]
