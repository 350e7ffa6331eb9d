"""The ``audit`` command line: parsing, dispatch and the one exception-to-exit mapping."""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import logging
import os
import signal
import sys

from audit import __version__, status_codes
from audit.commands import COMMANDS
from audit.core.errors import AuditError

log = logging.getLogger("audit")


class _Parser(argparse.ArgumentParser):
    """Usage errors in two lines (where to look, what was wrong), not the whole usage."""

    def error(self, message: str):
        print(f"usage: {self.prog} ... (see `{self.prog} --help`)\n{self.prog}: error: "
              f"{message}", file=sys.stderr)
        raise SystemExit(status_codes.INPUT_ERROR)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The top-level parser and each subcommand's (for errors with that usage)."""
    parser = _Parser(
        prog="audit",
        description="Audit image classifiers for waste-sorting robots: fairness across "
        "material classes, robustness, calibration, and the arm that acts on them.",
        allow_abbrev=False,
    )
    parser.add_argument("--version", action="version", version=f"waste-audit {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    subparsers = {}
    for name, info in COMMANDS.items():
        p = sub.add_parser(name, help=info.summary, description=info.summary,
                           allow_abbrev=False)
        importlib.import_module(info.module).add_arguments(p)
        subparsers[name] = p
    return parser, subparsers


def _quiet_broken_pipe() -> int:
    # `audit gate R --list-metrics | head`: the reader left; say nothing more.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except OSError:
        pass
    return status_codes.SUCCESS


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived: unwind like Ctrl-C (staging folders are removed), then
    exit 128 + the signal's number."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _on_signal(signum: int, frame) -> None:
    # Once: a second signal must not cut the clean-up of the first short.
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        with contextlib.suppress(ValueError, OSError):
            signal.signal(sig, signal.SIG_IGN)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _install_signal_handlers() -> None:
    """SIGTERM and SIGHUP unwind like SIGINT; a signal the caller ignores (nohup, a
    background job's SIGINT) stays ignored."""
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        current = signal.getsignal(sig)
        if current in (signal.SIG_DFL, signal.default_int_handler):
            with contextlib.suppress(ValueError, OSError):  # not the main thread
                signal.signal(sig, _on_signal)


def main(argv: list[str] | None = None) -> int:
    # --debug sets WASTE_AUDIT_DEBUG for this command only: a caller running main() in
    # its own process (tests, the Python API) keeps its environment.
    before = os.environ.get("WASTE_AUDIT_DEBUG")
    try:
        return _main(argv)
    finally:
        if before is None:
            os.environ.pop("WASTE_AUDIT_DEBUG", None)
        else:
            os.environ["WASTE_AUDIT_DEBUG"] = before


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        guess = difflib.get_close_matches(argv[0], list(COMMANDS), n=1)
        hint = f'; maybe you meant "{guess[0]}"' if guess else ""
        print(f'audit: error: unknown command "{argv[0]}"{hint}', file=sys.stderr)
        return status_codes.INPUT_ERROR
    parser, subparsers = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
    except SystemExit as exc:  # argparse exits 2 on usage errors, 0 on --help
        return int(exc.code or 0)
    if extra:  # one line with a suggestion, not the whole usage
        target = subparsers.get(getattr(args, "command", None), parser)
        print(f"usage: {target.prog} ... (see `{target.prog} --help`)\n"
              f"{target.prog}: error: {_unrecognised(extra, target)}", file=sys.stderr)
        return status_codes.INPUT_ERROR
    if args.command is None:
        parser.print_help(sys.stderr)
        return status_codes.INPUT_ERROR
    if args.debug:
        os.environ["WASTE_AUDIT_DEBUG"] = "1"
    # --debug: this tool's own debug lines and tracebacks, not every library's.
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    log.setLevel(logging.DEBUG if args.debug else logging.WARNING)
    _install_signal_handlers()
    try:
        module = importlib.import_module(COMMANDS[args.command].module)
        code = int(module.run(args))
        sys.stdout.flush()
        return code
    except AuditError as exc:
        log.debug("traceback", exc_info=True)
        print(f"audit: error: {_error_line(exc)}", file=sys.stderr)
        return status_codes.INPUT_ERROR
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except Terminated as exc:
        name = signal.Signals(exc.signum).name
        print(f"audit: terminated by {name}; nothing half-written was left behind",
              file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("audit: operation cancelled by user", file=sys.stderr)
        return status_codes.INTERRUPTED
    except Exception as exc:
        if args.debug:  # the traceback, but still the crash's own exit code (never 1)
            import traceback

            traceback.print_exc()
        print(f"audit: internal error (a bug in waste-audit): {type(exc).__name__}: "
              f"{_one_line(str(exc))[:200]}. Please report it with the output of "
              f"`audit --debug {args.command} ...`", file=sys.stderr)
        return status_codes.UNKNOWN_ERROR


def _unrecognised(extra: list[str], parser: argparse.ArgumentParser) -> str:
    """``unrecognized arguments: --dat; did you mean --data?``"""
    options = [o for a in parser._actions for o in a.option_strings]
    hints = []
    for arg in extra:
        if arg.startswith("-"):
            close = difflib.get_close_matches(arg.split("=", 1)[0], options, n=1, cutoff=0.6)
            if close:
                hints.append(f"{arg.split('=', 1)[0]}: did you mean {close[0]}?")
    return f"unrecognized arguments: {' '.join(extra)}" + ("; " + "; ".join(hints)
                                                           if hints else "")


def _error_line(exc: AuditError, limit: int = 400) -> str:
    """``message (fix)`` on one line. Too long, the longest words (paths, values) lose
    their middle first, then the message its end; the fix is never cut (the advice is what
    the user acts on, and the file named at the end of a message stays named)."""
    hint = _shorten(exc.hint or "", limit // 2)
    message = _shorten(exc.message, max(80, limit - len(hint) - 3))
    return f"{message} ({hint})" if hint else message


def _shorten(text: str, limit: int) -> str:
    words = text.split()
    while len(" ".join(words)) > limit:
        k = max(range(len(words)), key=lambda i: len(words[i]), default=None)
        if k is None or len(words[k]) <= 40:
            break
        w = words[k]
        keep = max(20, len(w) - (len(" ".join(words)) - limit) - 1)
        words[k] = w[: keep // 2] + "…" + w[len(w) - keep // 2:]
    return _one_line(" ".join(words), limit)


def _one_line(text: str, limit: int = 280) -> str:
    """Messages stay on one line: newlines folded, very long values cut."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


if __name__ == "__main__":
    sys.exit(main())
