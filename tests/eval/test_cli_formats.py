"""Every dataset format through ``coff show``, ``coff detect`` and ``coff eval`` from the command line,
and ``coff eval --predictions`` on ``coff detect`` output equal to ``coff eval`` itself (to 1e-9)."""
from __future__ import annotations

import json

import pytest

from coff.cli import main

SPLIT = {"opv2v": "test", "v2xset": "test", "v2v4real": "test", "kitti": "training"}
# coff detect writes what fusion gives, without the receiver's defence: compare with coff eval --defence off
EVAL_FLAGS = ["--no-studies", "--bootstrap", "0", "--device", "cpu", "--defence", "off"]


def _run(argv: list[str]) -> None:
    assert main(argv) == 0, f"coff {' '.join(argv)} failed"


@pytest.fixture(scope="module")
def direct_eval(format_roots, tmp_path_factory) -> dict:
    """``coff eval`` on every format: {format: metrics.json}; KITTI by its root, the split from its layout."""
    out = {}
    for name, root in format_roots.items():
        report = tmp_path_factory.mktemp(f"eval_{name}")
        where = ["--format", "kitti"] if name == "kitti" else ["--split", SPLIT[name]]
        _run(["eval", "--data", str(root), *where, "--out", str(report), *EVAL_FLAGS])
        out[name] = json.loads((report / "metrics.json").read_text())
    return out


@pytest.mark.parametrize("name", list(SPLIT))
def test_show_detect_eval_run_on_every_format(name, format_roots, direct_eval, tmp_path):
    root = format_roots[name]
    _run(["show", str(root), "--split", SPLIT[name], "--out", str(tmp_path / "frame.png")])
    assert (tmp_path / "frame.png").stat().st_size > 10_000
    _run(["detect", "--data", str(root), "--split", SPLIT[name], "--method", "fcooper", "--out", str(tmp_path / "p"),
          "--device", "cpu"])
    files = sorted((tmp_path / "p").glob("*/*.json"))
    assert len(files) == 2
    record = json.loads(files[0].read_text())
    assert record["method"] == "fcooper" and len(record["boxes"]) == len(record["scores"]) > 0
    metrics = direct_eval[name]
    assert metrics["counts"]["all"]["counted"] > 0
    assert 0 < metrics["methods"]["fcooper"]["all"]["all"]["ap"] <= 1
    if name == "kitti":  # single-agent data: the report says so instead of crediting cooperation
        assert any("No frame has a sender" in n for n in metrics["config"]["notes"])
        assert metrics["config"]["split"] == "training"  # taken from ROOT/training


def test_eval_of_a_folder_that_is_no_kitti_root_says_so_in_one_line(tmp_path, capsys):
    (tmp_path / "training" / "label_2").mkdir(parents=True)  # no velodyne scans
    assert main(["eval", "--data", str(tmp_path), "--format", "kitti", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("coff eval: error: ") and "not a KITTI root" in err and "\n" not in err


@pytest.mark.parametrize("method", ["fcooper", "late", "early"])
def test_eval_of_detect_output_equals_eval_direct(method, format_roots, direct_eval, tmp_path):
    root = format_roots["opv2v"]
    _run(["detect", "--data", str(root), "--split", "test", "--method", method, "--out", str(tmp_path / "p"),
          "--device", "cpu"])
    _run(["eval", "--data", str(root), "--split", "test", "--predictions", str(tmp_path / "p"),
          "--out", str(tmp_path / "r"), "--bootstrap", "0"])  # scores the files as they are
    scored = json.loads((tmp_path / "r" / "predictions_metrics.json").read_text())["methods"][method]
    direct = direct_eval["opv2v"]["methods"][method]
    for scenario, bins in direct.items():
        for b, block in bins.items():
            for key in ("tp", "fp", "gt"):
                assert scored[scenario][b][key] == block[key], (scenario, b, key)
            for key in ("ap", "precision", "recall"):
                if block[key] is None:
                    assert scored[scenario][b][key] is None
                else:
                    assert abs(scored[scenario][b][key] - block[key]) <= 1e-9, (scenario, b, key)


def test_predictions_for_another_receiver_are_refused(format_roots, tmp_path, capsys):
    root = format_roots["opv2v"]
    _run(["detect", "--data", str(root), "--split", "test", "--method", "ego", "--out", str(tmp_path / "p"),
          "--device", "cpu"])
    sender = json.loads(next((tmp_path / "p").glob("*/*.json")).read_text())["frame"]["receiver"] + 1
    code = main(["eval", "--data", str(root), "--split", "test", "--predictions", str(tmp_path / "p"),
                 "--ego", str(sender), "--out", str(tmp_path / "r")])
    assert code == 2 and "[frame.receiver]" in capsys.readouterr().err


def test_missing_prediction_files_are_an_error(format_roots, tmp_path, capsys):
    root = format_roots["opv2v"]
    _run(["detect", "--data", str(root), "--split", "test", "--method", "ego", "--out", str(tmp_path / "p"),
          "--device", "cpu"])
    next((tmp_path / "p").glob("*/*.json")).unlink()
    code = main(["eval", "--data", str(root), "--split", "test", "--predictions", str(tmp_path / "p"),
                 "--out", str(tmp_path / "r")])
    assert code == 2 and "1 of the 2 frames" in capsys.readouterr().err
