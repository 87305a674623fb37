"""Entry point of the `indoornav` command.

Each sub-command lives in `indoornav/commands/<name>.py` and exposes
`register(subparsers)`; it adds its parser and sets `func(args) -> int`.
Progress goes to stderr; with `--json` a command prints exactly one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Order is the order shown in --help.
COMMANDS = [
    "scene",
    "build",
    "grow",
    "refresh",
    "merge",
    "export",
    "demo",
    "localize",
    "serve",
    "route",
]


class UserError(Exception):
    """Bad input from the user: printed as a one-line message, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="indoornav", description="Indoor navigation from smartphone photos."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"indoornav.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"indoornav {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
