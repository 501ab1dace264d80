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


def test_last_quarter_gain_known_answers():
    from coff.train.curves import last_quarter_gain

    rows = [{"step": s, "val_ap50": ap} for s, ap in ((0, 0.30), (150, 0.40), (300, 0.45), (450, 0.50), (600, 0.505))]
    assert abs(last_quarter_gain(rows, 600) - 0.5) < 1e-9  # 50.5 - 50.0 (step 450 = 3/4 of 600)
    assert abs(last_quarter_gain(rows[:-1] + [{"step": 600, "val_ap50": 0.48}], 600) + 2.0) < 1e-9
    assert last_quarter_gain(rows[:-1], 600) != last_quarter_gain(rows[:-1], 600)  # unfinished run: NaN
    assert last_quarter_gain([], 600) != last_quarter_gain([], 600)
