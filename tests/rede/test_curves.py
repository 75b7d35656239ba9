"""Training-log curves: rede.curves (epoch_rows, training_curve, compare_table, `rede curves`),
rede.plots.plot_training_curves and the RUN/curves.png that training writes."""
from __future__ import annotations

import numpy as np
import pytest

from rede.cli import main
from rede.curves import RunLogError, compare_table, epoch_rows, training_curve
from rede.plots import plot_training_curves

HEADER = "epoch,step,kind,loss,val_add_s_auc\n"


def _log(tmp_path, body: str, name: str = "run"):
    run = tmp_path / name
    run.mkdir()
    (run / "log.csv").write_text(HEADER + body)
    return run


def test_epoch_rows_keeps_the_last_epoch_row_per_epoch_one_based(tmp_path):
    run = _log(tmp_path, "0,10,step,0.5,\n0,20,epoch,0.4,55.0\n1,30,step,0.3,\n"
                         "1,40,epoch,0.3,58.0\n1,40,epoch,0.3,59.5\n")
    rows = epoch_rows(run)                 # a folder or the file itself
    assert sorted(rows) == [1, 2]
    assert rows[2]["val_add_s_auc"] == "59.5"
    assert epoch_rows(run / "log.csv") == rows


def test_training_curve_skips_empty_cells_and_sorts(tmp_path):
    run = _log(tmp_path, "2,9,epoch,0.2,61.0\n0,3,epoch,0.4,\n1,6,epoch,0.3,58.0\n")
    e, v = training_curve(epoch_rows(run), "val_add_s_auc")
    assert e.tolist() == [2, 3]
    np.testing.assert_allclose(v, [58.0, 61.0])
    e, v = training_curve(epoch_rows(run), "no_such_column")
    assert e.size == 0 and v.size == 0


def test_epoch_rows_errors_name_the_file(tmp_path):
    with pytest.raises(RunLogError, match="missing"):
        epoch_rows(tmp_path / "missing")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(RunLogError, match="bad.csv"):
        epoch_rows(bad)


def test_compare_table_differences_and_gaps(tmp_path):
    a = epoch_rows(_log(tmp_path, "0,1,epoch,0.4,55.0\n1,2,epoch,0.3,58.0\n", "a"))
    b = epoch_rows(_log(tmp_path, "0,1,epoch,0.5,56.5\n", "b"))
    lines = compare_table({"a": a, "b": b}, ["val_add_s_auc", "loss"]).splitlines()
    assert lines[0].startswith("| epoch | a: val_add_s_auc | b: val_add_s_auc | b - a |")
    assert lines[2] == "| 1 | 55.00 | 56.50 | +1.50 | 0.40 | 0.50 | +0.10 |"
    assert lines[3] == "| 2 | 58.00 | - | - | 0.30 | - | - |"


def test_plot_training_curves_writes_a_png(tmp_path):
    a = epoch_rows(_log(tmp_path, "0,1,epoch,0.4,55.0\n1,2,epoch,0.3,58.0\n", "a"))
    b = epoch_rows(_log(tmp_path, "0,1,epoch,0.4,56.0\n", "b"))
    out = plot_training_curves({"a": a, "b": b}, ["val_add_s_auc", "loss"], tmp_path / "c.png",
                               mark_epoch=2)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rede_curves_command(tmp_path, capsys):
    a = _log(tmp_path, "0,1,epoch,0.4,55.0\n", "a")
    b = _log(tmp_path, "0,1,epoch,0.4,57.0\n", "b")
    png = tmp_path / "out" / "cmp.png"
    assert main(["curves", str(a), str(b), "--columns", "val_add_s_auc", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "| 1 | 55.00 | 57.00 | +2.00 |" in out and png.is_file()
    assert main(["curves", str(a), "--columns", "nope"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["curves", str(a), str(tmp_path / "none")]) == 2
    assert "no training log" in capsys.readouterr().err


def test_training_writes_curves_and_a_bad_log_only_warns(tmp_path, caplog):
    from rede.train import write_curves

    run = _log(tmp_path, "0,1,epoch,0.4,55.0\n1,2,epoch,0.3,\n", "run")
    assert write_curves(run / "log.csv") == run / "curves.png"
    assert (run / "curves.png").is_file()
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert write_curves(bad) is None
    assert "bad.csv" in caplog.text
