"""The ``jpanocal`` command.

Subcommands:

* ``demo``: the geometry demo on a built-in box room; writes ``geometry_demo.png``.

Each subcommand reports bad input as one line on stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_demo(args: argparse.Namespace) -> int:
    from jpanocal import demo

    path = demo.geometry_demo(Path(args.out), h=args.height, w=args.width)
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from jpanocal import __version__

    parser = argparse.ArgumentParser(prog="jpanocal", description="Test-time calibration of panoramic depth.")
    parser.add_argument("--version", action="version", version=f"jpanocal {__version__}")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("demo", help="geometry demo on a built-in box room")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=256)
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"jpanocal {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
