"""Every user mistake the CLI can meet ends in exit 2 and one line naming the culprit, with no
traceback, and leaves every file that existed before byte-identical. (The training, key and V2V node
cases are in tests/train and tests/v2v, next to their code.)"""
from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from coff.cli import main
from coff.model.detector import WEIGHTS_DIR

SCENARIO = "intersection_5_000"


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def work(format_roots, tmp_path) -> Path:
    """A private copy of the two-frame OPV2V set (data/) to break, and room for weights and configs."""
    shutil.copytree(format_roots["opv2v"], tmp_path / "data")
    return tmp_path


def fails_cleanly(argv: list[str], culprit: str, capsys, root: Path) -> str:
    """Run ``coff argv``: exit 2, one stderr line naming ``culprit``, no file under ``root`` changed."""
    before = snapshot(root)
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip() and "it/s]" not in line and "frame/s]" not in line]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"coff {argv[0]}: error:"), err
    assert culprit in lines[0], lines[0]
    assert "Traceback" not in err
    after = snapshot(root)
    assert {k: v for k, v in after.items() if k in before} == before  # nothing that existed changed
    return lines[0]


def _weights(work: Path, name: str, yaml_from: str | None = None) -> Path:
    folder = work / "weights"
    folder.mkdir(exist_ok=True)
    shutil.copy(WEIGHTS_DIR / f"{name}.safetensors", folder / f"{name}.safetensors")
    shutil.copy(WEIGHTS_DIR / f"{yaml_from or name}.yaml", folder / f"{name}.yaml")
    return folder / f"{name}.safetensors"


def _detect(work: Path, weights: Path) -> list[str]:
    return ["detect", "--data", str(work / "data"), "--split", "test", "--method", "ego", "--weights", str(weights),
            "--out", str(work / "preds"), "--device", "cpu"]


# ----------------------------------------------------------------------------------- weights

def test_bit_flipped_weights_are_refused_by_their_checksum(work, capsys):
    weights = _weights(work, "ego")
    raw = bytearray(weights.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    weights.write_bytes(bytes(raw))
    fails_cleanly(_detect(work, weights), "weights_sha256", capsys, work)


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_empty_or_truncated_weights(work, capsys, damage):
    weights = _weights(work, "ego")
    weights.write_bytes(b"" if damage == "empty" else weights.read_bytes()[:1000])
    (weights.with_suffix(".yaml")).write_text("\n".join(line for line in weights.with_suffix(".yaml").read_text()
                                                        .splitlines() if not line.startswith("weights_sha256")))
    with pytest.warns(UserWarning, match="cannot be verified"):
        fails_cleanly(_detect(work, weights), "ego.safetensors", capsys, work)


def test_weights_with_another_models_yaml(work, capsys):
    weights = _weights(work, "ego", yaml_from="fcooper")  # another checksum and another model (a wire codec)
    fails_cleanly(_detect(work, weights), "weights_sha256", capsys, work)
    yaml_path = weights.with_suffix(".yaml")  # without the checksum the shapes give it away
    yaml_path.write_text("\n".join(line for line in yaml_path.read_text().splitlines()
                                   if not line.startswith("weights_sha256")))
    with pytest.warns(UserWarning, match="cannot be verified"):
        fails_cleanly(_detect(work, weights), "do not fit the model", capsys, work)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda(work, capsys):
    argv = _detect(work, WEIGHTS_DIR / "ego.safetensors")
    argv[argv.index("--device") + 1] = "cuda"
    fails_cleanly(argv, "--device cuda", capsys, work)


# ----------------------------------------------------------------------------------- configs

@pytest.mark.parametrize("text, culprit", [
    ("y: two\n", "[y]"),
    ("max_senders: 2.5\n", "[max_senders]"),
    ("y: -3\n", "y and x_max must be > 0"),
    ("y: .nan\n", "[y]"),
    ("t1: 0.1\n  t2: [\n", "invalid yaml"),
    ("y: 2\nwobble: 1\n", "[wobble]"),
])
def test_bad_fusion_configs(work, capsys, text, culprit):
    config = work / "fusion.yaml"
    config.write_text(text)
    argv = _detect(work, WEIGHTS_DIR / "ego.safetensors") + ["--fusion-config", str(config)]
    line = fails_cleanly(argv, culprit, capsys, work)
    assert "fusion.yaml" in line


# ----------------------------------------------------------------------------------- data

def test_pcd_whose_header_claims_half_its_points(work, capsys):
    pcd = next((work / "data/test" / SCENARIO).glob("*/000068.pcd"))
    raw = pcd.read_bytes()
    head, body = raw.split(b"DATA binary\n", 1)
    n = int(head.split(b"POINTS ")[1].split(b"\n")[0])
    head = head.replace(f"WIDTH {n}\n".encode(), f"WIDTH {n // 2}\n".encode())
    head = head.replace(f"POINTS {n}\n".encode(), f"POINTS {n // 2}\n".encode())
    pcd.write_bytes(head + b"DATA binary\n" + body)
    fails_cleanly(["show", str(work / "data"), "--split", "test", "--out", str(work / "f.png")], "[POINTS]",
                  capsys, work)


def test_empty_split(work, capsys):
    (work / "data" / "validate").mkdir()
    argv = ["detect", "--data", str(work / "data"), "--split", "validate", "--method", "ego", "--out", str(work / "p")]
    fails_cleanly(argv, "no frames", capsys, work)


def test_negative_view_range(work, capsys):
    fails_cleanly(["show", str(work / "data"), "--split", "test", "--range", "-10", "--out", str(work / "f.png")],
                  "--range", capsys, work)


def test_missing_dataset_folder(work, capsys):
    fails_cleanly(["eval", "--data", str(work / "nope"), "--out", str(work / "r")], "nope", capsys, work)


# ----------------------------------------------------------------------------------- writing

def test_simulate_into_an_existing_scenario_is_refused(work, capsys):
    argv = ["simulate", "--scenario", "intersection", "--senders", "1", "--frames", "1", "--split", "test",
            "--seed", "5", "--out", str(work / "data")]
    fails_cleanly(argv, "--overwrite", capsys, work)
    assert main(argv + ["--overwrite"]) == 0  # asked for: replaced whole, not mixed
    stamps = {p.stem for p in (work / "data/test" / SCENARIO).glob("*/*.pcd")}
    assert stamps == {"000068"}


def test_simulate_out_at_a_file(work, capsys):
    (work / "afile").write_text("mine")
    fails_cleanly(["simulate", "--frames", "1", "--out", str(work / "afile")], "is a file", capsys, work)


def test_simulate_on_a_full_disk(work, capsys, monkeypatch):
    import coff.data.opv2v as opv2v

    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(opv2v, "write_pcd", full)
    line = fails_cleanly(["simulate", "--frames", "1", "--split", "test", "--out", str(work / "new")],
                         "No space left on device", capsys, work)
    assert ".pcd" in line
    # only the hidden .partial folder is left: no reader takes a half-written scenario for a whole one
    assert [p.name for p in (work / "new/test").iterdir() if not p.name.startswith(".")] == []


def test_an_optional_method_without_weights_asks_for_them(work, capsys):
    argv = ["detect", "--data", str(work / "data"), "--split", "test", "--method", "provmax",
            "--out", str(work / "preds"), "--device", "cpu"]
    fails_cleanly(argv, "--weights", capsys, work)
    plain = _weights(work, "fcooper")  # F-Cooper's weights have no provmax module: refused, not run as F-Cooper
    fails_cleanly([*argv, "--weights", str(plain)], "provenance", capsys, work)


def test_detect_does_not_replace_predictions_without_overwrite(work, capsys):
    argv = _detect(work, WEIGHTS_DIR / "ego.safetensors")
    assert main(argv) == 0
    capsys.readouterr()
    fails_cleanly(argv, "--overwrite", capsys, work)
    assert main(argv + ["--overwrite"]) == 0


def test_calibrate_does_not_replace_its_output(work, capsys):
    (work / "calib.yaml").write_text("y: 3.0\n")
    fails_cleanly(["calibrate", "--data", str(work / "data"), "--out", str(work / "calib.yaml")], "--overwrite",
                  capsys, work)


def test_a_real_process_prints_no_traceback(work):
    """The same path end to end: the installed entry point, a bad flag value, one line, exit 2."""
    run = subprocess.run([sys.executable, "-m", "coff.cli", "show", str(work / "data"), "--range", "-1"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines() == ["coff show: error: --range must be a half-width > 0 metres, got -1"]


def test_every_command_prints_its_help(capsys):
    from coff.cli import build_parser

    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices  # argparse keeps the sub-parsers here
    for name, sub in commands.items():
        sub.format_help()  # a stray '%' in a help string raises here, as `coff NAME --help` would
        nested = [a for a in sub._actions if a.__class__.__name__ == "_SubParsersAction"]
        for action in nested:
            for child in action.choices.values():
                child.format_help()
    assert {"simulate", "show", "train", "detect", "eval", "calibrate", "demo", "reproduce"} <= set(commands)
    parser.format_help()


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
def test_simulate_into_a_read_only_folder(work, capsys):
    locked = work / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        fails_cleanly(["simulate", "--frames", "1", "--out", str(locked)], "Permission denied", capsys, work)
    finally:
        locked.chmod(0o700)
