"""Every ``rede`` command answers --help, and user errors are one line with exit code 2."""
import subprocess
import sys

import pytest

from rede.cli import COMMANDS, main


def _run(*args):
    return subprocess.run([sys.executable, "-m", "rede.cli", *args], capture_output=True, text=True)


def test_top_level_help_lists_every_command():
    out = _run("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert name in out.stdout


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_subcommand_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert "usage: rede " + name in capsys.readouterr().out


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_bad_config_file_is_one_line(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("scenes: [unclosed\n")
    out = _run("datagen", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.yaml" in lines[0]
    cfg.write_text("no_such_key: 1\n")
    out = _run("datagen", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and "no_such_key" in out.stderr
