"""``constrained-servo print``: the plate and the board at true size, read back from a raster.

Each PDF is rasterised at a known resolution with poppler's ``pdftoppm``; the tags (or the
board) are detected in the raster and their printed sizes measured in millimetres.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from constrained_servo.cli import main
from constrained_servo.exceptions import InvalidInputError, UnknownNameError
from constrained_servo.robot.setup import load_robot
from constrained_servo.setup.printing import (
    PAPERS,
    plate_drawing,
    write_board_pdf,
    write_plate_pdf,
)
from constrained_servo.vision import detect_all
from constrained_servo.vision.calibration import parse_board_spec

DPI = 200
PX_PER_MM = DPI / 25.4


def _raster(pdf, tmp_path):
    """The PDF's single page as a grey image at ``DPI``."""
    if shutil.which("pdftoppm") is None:
        if os.environ.get("CI"):
            pytest.fail("pdftoppm (Debian poppler-utils) is missing under CI")
        pytest.skip("pdftoppm (Debian poppler-utils) is not installed")
    stem = tmp_path / "page"
    subprocess.run(
        ["pdftoppm", "-r", str(DPI), "-gray", "-png", "-singlefile", str(pdf), str(stem)],
        check=True,
    )
    img = cv2.imread(str(stem) + ".png", cv2.IMREAD_GRAYSCALE)
    assert img is not None
    return img


def _scale_bar_mm(img, layout):
    """Length of the black scale bar measured along its middle row [mm]."""
    left, top, _, h = layout.scale_bar_mm
    row = img[int(round((top + h / 2) * PX_PER_MM))]
    start = int(round((left - 3.0) * PX_PER_MM))
    dark = row[start:] < 128
    first = int(np.argmax(dark))
    last = first + int(np.argmin(dark[first:]))
    # Edge to edge, with the antialiased end pixels counted by their coverage.
    cover = (255.0 - row[start:].astype(float)) / 255.0
    length_px = cover[first - 1 : last + 1].sum()
    return length_px / PX_PER_MM


@pytest.mark.parametrize("paper", ["a4", "letter"])
def test_plate_pdf_true_size(tmp_path, paper):
    setup = load_robot("panda")
    pdf = tmp_path / "plate.pdf"
    write_plate_pdf(setup, pdf, paper)  # matplotlib imported (once per process, ~1 s)
    t0 = time.perf_counter()
    layout = write_plate_pdf(setup, pdf, paper)
    assert time.perf_counter() - t0 < 2.0
    img = _raster(pdf, tmp_path)
    page = PAPERS[paper]
    assert abs(img.shape[1] - page[0] * PX_PER_MM) <= 1.0  # the page, portrait, at 100 %
    assert abs(img.shape[0] - page[1] * PX_PER_MM) <= 1.0
    dets = {d.id: d for d in detect_all(img, setup.tags.family)}
    assert sorted(dets) == sorted(setup.tags.ids)
    size_mm = 1e3 * setup.tags.size_m
    for d in dets.values():
        sides = np.linalg.norm(d.corners - np.roll(d.corners, -1, axis=0), axis=1)
        assert abs(sides.mean() / PX_PER_MM / size_mm - 1.0) < 0.005, sides / PX_PER_MM
    # The tags' centres are the control points' distances apart (the layout is exact).
    pts = setup.points_tool
    for (i, a), (j, b) in itertools.combinations(enumerate(setup.tags.ids), 2):
        printed = np.linalg.norm(dets[a].center - dets[b].center) / PX_PER_MM
        assert abs(printed - 1e3 * np.linalg.norm(pts[i] - pts[j])) < 0.3  # [mm]
    # Tag top edges point along [tags].up: on the page, up (-v) for every tag.
    for d in dets.values():
        top_mid, bottom_mid = d.corners[:2].mean(axis=0), d.corners[2:].mean(axis=0)
        assert top_mid[1] < bottom_mid[1] - 0.9 * size_mm * PX_PER_MM
    assert abs(_scale_bar_mm(img, layout) - 100.0) < 0.5
    # The plate as drawn and its frame: the centre of the tags is the plate frame's
    # (0, 0) shifted by the mean of the tag centres.
    drawing = plate_drawing(setup)
    left, top, w, h = layout.item_mm
    centre_px = np.array([left + w / 2, top + h / 2]) * PX_PER_MM
    mean_det = np.mean([d.center for d in dets.values()], axis=0)
    expect = centre_px + np.array([1, -1]) * drawing.centres_mm.mean(axis=0) * PX_PER_MM
    np.testing.assert_allclose(mean_det, expect, atol=1.5)
    np.testing.assert_allclose(drawing.tool_T_plate.rotation[:, 2], setup.tags.normal, atol=1e-12)


@pytest.mark.parametrize(
    "spec, paper",
    [("charuco:6x4:0.04:0.03:DICT_4X4_50", "a4"), ("chessboard:9x6:0.025", "letter")],
)
def test_board_pdf_true_size(tmp_path, spec, paper):
    board = parse_board_spec(spec)
    pdf = tmp_path / "board.pdf"
    write_board_pdf(spec, pdf, paper)  # matplotlib imported
    t0 = time.perf_counter()
    layout = write_board_pdf(spec, pdf, paper)
    assert time.perf_counter() - t0 < 2.0
    img = _raster(pdf, tmp_path)
    obs = board.detect(img)
    assert obs is not None
    n_all = len(board.corners_3d())
    assert len(obs.ids) == n_all
    # Every pair of corners: printed distance / true distance = 1 within 0.5 %.
    d_img = np.linalg.norm(obs.image_points[:, None] - obs.image_points[None], axis=2)
    d_obj = 1e3 * np.linalg.norm(obs.object_points[:, None] - obs.object_points[None], axis=2)
    far = d_obj > 2e3 * board.square_m
    ratio = d_img[far] / PX_PER_MM / d_obj[far]
    assert abs(np.median(ratio) - 1.0) < 0.005 and np.abs(ratio - 1.0).max() < 0.005
    assert abs(_scale_bar_mm(img, layout) - 100.0) < 0.5


def test_print_bad_input_before_work(tmp_path, capsys):
    out = tmp_path / "x.pdf"
    cases = [
        (
            ["print", "board", "--board", "charuco:7x5:0.04", "--out", str(out)],
            "--board: board spec",
        ),
        (["print", "board", "--board", "chessboard:9x6:0.05", "--out", str(out)], "--paper"),
        (
            [
                "print",
                "board",
                "--board",
                "chessboard:4x3:0.02",
                "--paper",
                "a5",
                "--out",
                str(out),
            ],
            "--paper",
        ),
        (["print", "plate", "--robot", "nope", "--out", str(out)], "nope"),
    ]
    for argv, word in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 or err[-1].startswith("constrained-servo print"), err
        assert word in err[-1], (argv, err)
        assert not out.exists()
    with pytest.raises(UnknownNameError, match="valid choices: a4, letter"):
        write_board_pdf("chessboard:4x3:0.02", out, "a5")
    with pytest.raises(InvalidInputError, match="--paper: the board"):
        write_board_pdf("charuco:7x5:0.04:0.03:DICT_4X4_50", out, "a4")
    assert not out.exists()


def test_plate_too_large_for_the_paper(tmp_path, capsys):
    # The Panda's plate scaled 1.5 times: 277 mm across, more than A4 gives; A3 takes it.
    text = (Path(__file__).resolve().parent.parent / "robots" / "panda.toml").read_text()
    text = text.replace("0.04375", "0.065625").replace("0.02625", "0.039375")
    text = text.replace("[0.085,", "[0.0675,").replace("[0.155,", "[0.1725,")
    text = text.replace("size = 0.056", "size = 0.084")
    robot = tmp_path / "big.toml"
    robot.write_text(text)
    out = tmp_path / "plate.pdf"
    assert main(["print", "plate", "--robot", str(robot), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--paper: the plate needs" in err and "a4" in err and not out.exists()
    assert main(["print", "plate", "--robot", str(robot), "--out", str(out), "--paper", "a3"]) == 0
    assert "plate.pdf" in capsys.readouterr().out and out.exists()


def test_cli_print_writes_both(tmp_path, capsys):
    plate, board = tmp_path / "p" / "plate.pdf", tmp_path / "board.pdf"
    assert main(["print", "plate", "--robot", "panda", "--out", str(plate)]) == 0
    text = capsys.readouterr().out
    assert str(plate) in text and "100 %" in text
    assert plate.read_bytes().startswith(b"%PDF")
    assert main(["print", "board", "--board", "chessboard:7x5:0.03", "--out", str(board)]) == 0
    assert "landscape" in capsys.readouterr().out or board.exists()
    assert board.read_bytes().startswith(b"%PDF")


def test_help_of_the_new_subcommands(capsys):
    for argv in (["print", "--help"], ["print", "plate", "--help"], ["export-rig", "--help"]):
        assert main(argv) == 0, argv
        out = capsys.readouterr().out
        assert "usage:" in out and ":mod:" not in out
    assert main(["print", "board", "--help"]) == 0
    assert "{a4,letter,a3}" in capsys.readouterr().out  # the choices in the usage
