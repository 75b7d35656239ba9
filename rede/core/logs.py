"""Logging and progress bars, set up once by the ``rede`` command.

Library code logs through :mod:`logging` (``log = logging.getLogger(__name__)``) and never
prints; :func:`configure_logging` (called by :func:`rede.cli.main`, ``-v`` / ``-q``) sends
the records to stderr: INFO as bare lines, warnings and errors prefixed with their level.
:func:`progress_bar` is tqdm that stays quiet when it is disabled, when stderr is not a
terminal (a log file gets the INFO lines, not thousands of bar redraws), or with
``REDE_PROGRESS=0``; ``REDE_PROGRESS=1`` forces bars on.  Standard library only.
"""
from __future__ import annotations

import logging
import os
import sys

_HANDLER_NAME = "rede-cli"


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.exc_info:
            msg += "\n" + self.formatException(record.exc_info)
        if record.levelno == logging.INFO:
            return msg
        if record.levelno < logging.INFO:
            return f"debug {record.name}: {msg}"
        return f"{record.levelname.lower()}: {msg}"


class _StderrHandler(logging.StreamHandler):
    """A handler writing to whatever ``sys.stderr`` is at the time of each record (so a
    replaced stderr, as test runners and notebooks do, never leaves it on a closed stream)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def configure_logging(verbosity: int = 0, stream=None) -> None:
    """Route log records to ``stream`` (default stderr): ``verbosity`` < 0 warnings and
    errors only, 0 also INFO, > 0 also DEBUG.  Idempotent: replaces its own handler."""
    level = logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG
    root = logging.getLogger()
    for h in list(root.handlers):
        if h.get_name() == _HANDLER_NAME:
            root.removeHandler(h)
    handler = logging.StreamHandler(stream) if stream is not None else _StderrHandler()
    handler.set_name(_HANDLER_NAME)
    handler.setFormatter(_Formatter())
    root.addHandler(handler)
    root.setLevel(level)
    for noisy in ("matplotlib", "PIL", "trimesh", "urllib3", "OpenGL"):
        logging.getLogger(noisy).setLevel(max(level, logging.WARNING))


def progress_enabled(enabled: bool = True) -> bool:
    """Whether a progress bar asked for with ``enabled`` should draw (see the module)."""
    forced = os.environ.get("REDE_PROGRESS")
    if not enabled or forced == "0":
        return False
    if forced == "1":
        return True
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


def progress_bar(iterable=None, enabled: bool = True, **kwargs):
    """``tqdm(iterable, **kwargs)``, disabled unless :func:`progress_enabled`."""
    from tqdm import tqdm
    return tqdm(iterable, disable=not progress_enabled(enabled), **kwargs)
