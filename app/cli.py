"""The ``trackbench`` command line.

Each command is one ``add_parser`` block in ``build_parser`` plus one ``cmd_<name>`` handler that
takes the parsed arguments and returns the exit code. Heavy modules are imported inside the
handlers so that ``trackbench --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from app import __version__

# Figure name on the command line -> (module, writer function).
FIGURES = {
    "fig6": ("app.figures", "write_fig6"),
    "sec52": ("app.reproduction", "write_sec52"),
}


def cmd_figures(args: argparse.Namespace) -> int:
    """Write one of the paper's figures (PNGs and CSV data) into a directory."""
    module_name, function = FIGURES[args.figure]
    # import_module (not `from app import figures`) so that tests can stand in a fake module.
    write = getattr(importlib.import_module(module_name), function)
    options = {"doc": Path(args.doc)} if args.doc else {}
    for path in write(Path(args.out), progress=not args.no_progress, **options):
        print(path)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="trackbench",
        description="Test management for a dual-side load-simulation bench for tracked vehicles.",
    )
    parser.add_argument("--version", action="version", version=f"trackbench {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = commands.add_parser("figures", help="reproduce a figure of the paper")
    p.add_argument("figure", choices=sorted(FIGURES), help="which figure")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    p.add_argument(
        "--doc", metavar="FILE", help="also write the comparison into this Markdown document"
    )
    p.set_defaults(handler=cmd_figures)

    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        # argparse exits on --help, --version and usage errors; return its code instead, so that
        # main() always returns an exit code (the console script passes it to sys.exit).
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return args.handler(args)
    except ValueError as exc:
        # Bad input from the user (a profile, a parameter): a message, not a traceback.
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
