"""Logging set-up by the rede command, progress bars off the terminal, and which errors are
one line (the user's input) and which keep their traceback (bugs)."""
import logging

import pytest

from rede import cli
from rede.core.logs import configure_logging, progress_enabled


def test_library_records_reach_stderr_with_their_level(capsys):
    configure_logging(0)
    log = logging.getLogger("rede.some_module")
    log.info("training on 12 samples")
    log.debug("hidden at the default verbosity")
    log.warning("something odd")
    err = capsys.readouterr().err.splitlines()
    assert err == ["training on 12 samples", "warning: something odd"]
    configure_logging(-1)
    log.info("quiet now")
    log.error("but not this")
    assert capsys.readouterr().err.splitlines() == ["error: but not this"]
    configure_logging(1)
    log.debug("details")
    assert "debug rede.some_module: details" in capsys.readouterr().err
    configure_logging(0)
    assert sum(h.get_name() == "rede-cli" for h in logging.getLogger().handlers) == 1


def test_progress_bars_only_on_a_terminal(monkeypatch):
    monkeypatch.delenv("REDE_PROGRESS", raising=False)
    import sys

    class Tty:
        def isatty(self):
            return True
    monkeypatch.setattr(sys, "stderr", Tty())
    assert progress_enabled(True) and not progress_enabled(False)
    monkeypatch.setenv("REDE_PROGRESS", "0")
    assert not progress_enabled(True)
    monkeypatch.setattr(sys, "stderr", open("/dev/null", "w"))
    monkeypatch.setenv("REDE_PROGRESS", "1")
    assert progress_enabled(True)
    monkeypatch.delenv("REDE_PROGRESS")
    assert not progress_enabled(True)                 # a log file: no bar redraws


def _command(monkeypatch, exc):
    def run(args):
        raise exc
    monkeypatch.setitem(cli.COMMANDS, "boom", ("rede.cli", "test command"))
    monkeypatch.setattr(cli, "add_arguments", lambda p: None, raising=False)
    monkeypatch.setattr(cli, "run", run, raising=False)


def test_input_errors_are_one_line_and_bugs_keep_their_traceback(monkeypatch, capsys, tmp_path):
    missing = tmp_path / "nope.yaml"
    _command(monkeypatch, FileNotFoundError(2, "No such file or directory", str(missing)))
    assert cli.main(["boom"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0]
    with pytest.raises(FileNotFoundError):             # -v: the traceback
        cli.main(["-v", "boom"])
    _command(monkeypatch, OSError("disk controller on fire"))     # no file named: a bug
    with pytest.raises(OSError, match="controller"):
        cli.main(["boom"])
    _command(monkeypatch, RuntimeError("a bug"))
    with pytest.raises(RuntimeError):
        cli.main(["boom"])


def test_fetch_progress_lines_are_visible(tmp_path, capsys):
    """rede assets fetch-ycb's info lines (an object already there) reach the user."""
    from sim.scene.ycb_fetch import YCBV_OBJECTS
    out = tmp_path / "ycb"
    g = out / YCBV_OBJECTS[0] / "google_16k"
    g.mkdir(parents=True)
    (g / "textured.obj").write_text("mtllib textured.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (g / "textured.mtl").write_text("newmtl m\nmap_Kd texture_map.png\n")
    (g / "texture_map.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    assert cli.main(["assets", "fetch-ycb", "--out", str(out), "--objects", YCBV_OBJECTS[0],
                     "--quiet"]) == 0
    assert "already complete" in capsys.readouterr().err
