import json

from coff.train.curves import plot_loss_curve, read_metrics


def test_loss_curve_splits_rows_and_writes_png(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"step": s, "total": 3.0 / s, "cls": 1.0} for s in (10, 20, 30)] + [{"step": 30, "val_loss": 0.2}]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    train, val = read_metrics(run / "metrics.jsonl")
    assert [r["step"] for r in train] == [10, 20, 30] and val == [{"step": 30, "val_loss": 0.2}]
    out = plot_loss_curve({"maxout": run}, tmp_path / "loss.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
