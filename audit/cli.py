"""The ``audit`` command line: parsing, dispatch and the one exception-to-exit mapping."""

from __future__ import annotations

import argparse
import difflib
import importlib
import logging
import os
import sys

from audit import __version__, status_codes
from audit.commands import COMMANDS
from audit.errors import AuditError

log = logging.getLogger("audit")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="audit",
        description="Audit image classifiers for waste-sorting robots: fairness across "
        "material classes, robustness, calibration, and the arm that acts on them.",
    )
    parser.add_argument("--version", action="version", version=f"waste-audit {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, info in COMMANDS.items():
        p = sub.add_parser(name, help=info.summary, description=info.summary)
        importlib.import_module(info.module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        guess = difflib.get_close_matches(argv[0], list(COMMANDS), n=1)
        hint = f'; maybe you meant "{guess[0]}"' if guess else ""
        print(f'audit: error: unknown command "{argv[0]}"{hint}', file=sys.stderr)
        return status_codes.INPUT_ERROR
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on usage errors, 0 on --help
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help()
        return status_codes.SUCCESS
    if args.debug:
        os.environ["WASTE_AUDIT_DEBUG"] = "1"
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(message)s")
    module = importlib.import_module(COMMANDS[args.command].module)
    try:
        return int(module.run(args))
    except AuditError as exc:
        log.debug("traceback", exc_info=True)
        print(f"audit: error: {exc}", file=sys.stderr)
        return status_codes.INPUT_ERROR
    except KeyboardInterrupt:
        print("audit: operation cancelled by user", file=sys.stderr)
        return status_codes.INTERRUPTED
    except Exception as exc:
        if args.debug:
            raise
        print(f"audit: internal error: {type(exc).__name__}: {exc} "
              "(rerun with --debug for the traceback and report it)", file=sys.stderr)
        return status_codes.UNKNOWN_ERROR


if __name__ == "__main__":
    sys.exit(main())
