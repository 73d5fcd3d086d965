"""The ``lineslam`` command.

Each subcommand parses its arguments, calls library functions, prints a human summary (or JSON
with ``--json``) and maps deliberate errors (:class:`features.LineslamError`) to one line on
stderr and exit code 1. Subcommands grow with the issues.
"""

from __future__ import annotations

import argparse
import json
import sys
from importlib.metadata import PackageNotFoundError, version

from features.errors import LineslamError


def package_version() -> str:
    try:
        return version("lineslam")
    except PackageNotFoundError:  # running from a source tree without an install
        return "0+unknown"


def _cmd_demo(args: argparse.Namespace) -> int:
    from slam.demo_scan import describe_lines, extract_demo_scan

    result = extract_demo_scan(seed=args.seed, policy=args.noise)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(describe_lines(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lineslam",
        description="Line-feature SLAM for SICK PLS/LMS scanners with random and systematic "
        "line uncertainty (Diosi & Kleeman, ACRA 2003).",
    )
    parser.add_argument("--version", action="version", version=f"lineslam {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="the main job on the built-in default",
        description="Extract lines with random covariance and systematic bounds from a built-in "
        "simulated corridor scan (the SLAM demo replaces this once the back ends exist).",
    )
    demo.add_argument("--seed", type=int, default=7, help="seed of the simulated scan (default 7)")
    demo.add_argument(
        "--noise",
        default="inflated",
        choices=["naive", "inflated", "inflated-sources"],
        help="noise policy for the reported covariance (default inflated)",
    )
    demo.add_argument("--json", action="store_true", help="print the result as JSON")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args))
    except LineslamError as exc:
        print(f"lineslam {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
