"""The ``radtri`` command line: argument parsing only, no logic of its own."""

from __future__ import annotations

import argparse
import sys

from pipeline import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="radtri",
        description="Analytical radial triangulation of a strip of scanned aerial film "
                    "photographs (after B. Hallert, 1957).")
    parser.add_argument("--version", action="version", version=f"radtri {__version__}")
    parser.add_subparsers(dest="command")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
