"""Training-log curves (rede.plots.epoch_rows / training_curve / plot_training_curves)."""
from __future__ import annotations

import numpy as np
import pytest

from rede.plots import epoch_rows, plot_training_curves, training_curve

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
    with pytest.raises(FileNotFoundError, match="missing"):
        epoch_rows(tmp_path / "missing")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="bad.csv"):
        epoch_rows(bad)


def test_plot_training_curves_writes_a_png(tmp_path):
    a = epoch_rows(_log(tmp_path, "0,1,epoch,0.4,55.0\n1,2,epoch,0.3,58.0\n", "a"))
    b = epoch_rows(_log(tmp_path, "0,1,epoch,0.4,56.0\n", "b"))
    out = plot_training_curves({"a": a, "b": b}, ["val_add_s_auc", "loss"], tmp_path / "c.png",
                               mark_epoch=2)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_training_writes_curves_and_a_bad_log_only_warns(tmp_path, caplog):
    from rede.train import write_curves

    run = _log(tmp_path, "0,1,epoch,0.4,55.0\n1,2,epoch,0.3,\n", "run")
    assert write_curves(run / "log.csv") == run / "curves.png"
    assert (run / "curves.png").is_file()
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert write_curves(bad) is None
    assert "bad.csv" in caplog.text
