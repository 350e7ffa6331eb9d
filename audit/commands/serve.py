"""``audit serve DIR``: the reviewer's workbench over an archive or one audit folder.

Binds 127.0.0.1 by default. Any other ``--host`` needs ``--token`` (or ``--token
generate``, which prints a new one): every request without it is then refused with 401.
"""

from __future__ import annotations

import argparse

from reports.serve import LOOPBACK


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", help="an archive folder, or the --out folder of one audit")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; "
                   "any other needs --token)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0: any free)")
    p.add_argument("--token", help="require this token on every request; 'generate' prints "
                   "a new one")
    p.add_argument("--allowed-signers", help="the reviewers' allowed_signers file (kept "
                   "outside the archive); it wins over the archive's own record")


def run(args: argparse.Namespace) -> int:
    import secrets

    from audit.core.errors import ConfigError
    from audit.core.progress import say

    try:
        import starlette  # noqa: F401
        import uvicorn
    except ImportError:
        raise ConfigError("`audit serve` needs Starlette, uvicorn and DuckDB",
                          "pip install 'waste-audit[serve]'") from None
    token = args.token
    if token == "generate":
        token = secrets.token_urlsafe(24)
        print(f"token: {token}")
    loopback = args.host in LOOPBACK
    if not loopback and not token:
        raise ConfigError(f"--host {args.host} exposes the audits beyond this machine",
                          "pass --token TOKEN (or --token generate), or bind 127.0.0.1")
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0 to 65535, not {args.port}")
    from reports.serve import create_app
    from reports.workbench import NotFound

    try:
        app = create_app(args.folder, token=token, allowed_signers=args.allowed_signers,
                         hosts=LOOPBACK if loopback else ("*",))
    except NotFound as exc:
        raise ConfigError(exc.message, exc.hint) from None
    sock = _bound(args.host, args.port)
    port = sock.getsockname()[1]  # the one the system chose for --port 0
    say(f"workbench on http://{args.host}:{port}/ (Ctrl-C to stop)")
    uvicorn.Server(uvicorn.Config(app, log_level="warning")).run(sockets=[sock])
    return 0


def _bound(host: str, port: int):
    """A listening socket on (host, port), bound here so that a port in use is one line
    (exit 2) and ``--port 0`` prints the port it got."""
    import socket

    from audit.core.errors import ConfigError

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot listen on {host}:{port} ({exc.strerror or exc})",
                          "pass another --port (0: any free one)") from None
    sock.listen(128)
    return sock
