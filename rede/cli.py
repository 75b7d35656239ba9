"""The ``rede`` console command: one entry point, one subcommand per stage.

Each subcommand lives in the module that owns its stage and exposes two functions:
``add_arguments(parser)`` (cheap: argparse only, no heavy imports) and ``run(args) -> int``.
They are registered in :data:`COMMANDS` and imported only when needed, so ``rede --help``
stays fast and a missing optional dependency only breaks the subcommand that needs it.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from rede.core.errors import UserError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "assets": ("sim.assets_cli", "object assets: download YCB models, build grasp sets"),
    "datagen": ("datagen.cli", "generate a synthetic BOP data set of cluttered RGB-D scenes"),
    "inspect": ("datagen.inspect", "write a contact-sheet PNG per scene of a BOP split"),
    "train": ("rede.train", "train the REDE estimator on a BOP split"),
    "train-refiner": ("rede.train_refiner", "train the iterative pose refiner on a trained, "
                                            "frozen estimator (writes refined.pt)"),
    "ensemble": ("rede.ensemble", "pack trained checkpoints into one ensemble checkpoint whose "
                                  "DOE bank pools the members' fits"),
    "eval": ("rede.evaluate", "evaluate a checkpoint on a BOP split or YCB-Video (tables and plots)"),
    "grasp": ("sim.grasp.runner", "clutter-removal episodes: pick success with a pose source"),
    "curves": ("rede.curves", "training runs' per-epoch figures side by side (markdown) and "
                              "as curves (PNG)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rede", description="REDE-Sim: synthetic RGB-D data, REDE 6D pose estimation, "
                                 "and pick-from-clutter evaluation.")
    parser.add_argument("-v", "--verbose", dest="log_verbose", action="count", default=0,
                        help="more log lines (debug records; tracebacks of file errors too)")
    parser.add_argument("-q", "--quiet", dest="log_quiet", action="store_true",
                        help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


#: file errors that name the user's own input (a path): one line, not a traceback
INPUT_ERRORS = (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
                PermissionError)


def main(argv: list[str] | None = None) -> int:
    from rede.core.logs import configure_logging
    parser = build_parser()
    args = parser.parse_args(argv)
    verbosity = -1 if args.log_quiet else int(args.log_verbose)
    configure_logging(verbosity)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("rede: interrupted", file=sys.stderr)
        return 130
    except UserError as e:
        print(f"rede {args.command}: error: {e}", file=sys.stderr)
        return 2
    except INPUT_ERRORS as e:
        if verbosity > 0 or getattr(e, "filename", None) is None:
            raise                                # a bug, not the user's path: show where
        print(f"rede {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
