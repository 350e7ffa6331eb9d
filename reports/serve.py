"""``audit serve``: the reviewer's workbench, an ASGI app (Starlette) over one folder of
audits (:class:`reports.workbench.Workbench`).

Read-only and closed by default: it never writes into the folder (thumbnails go to the
user's cache folder), serves only the files an archive entry's manifest lists and only
when their sha256 still matches, answers every refused request with a 4xx and one line,
and sends ``Content-Security-Policy: default-src 'self'`` (no script, no external
resource: the pages are plain HTML and one stylesheet shipped here). With a token, every
request must carry it (``Authorization: Bearer``, or ``?token=`` once: it is then kept in
an HttpOnly cookie).
"""

from __future__ import annotations

import hashlib
import hmac
import io
import os
import time
from pathlib import Path
from urllib.parse import urlencode

from reports.workbench import NotFound, QueryError, Workbench

#: What every page may load: itself, and images it serves or inlines.
CSP = ("default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'none'; "
       "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
#: An entry's own report.html (inline styles, data-URI images, no script).
REPORT_CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
              "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
THUMB_SIDE = 256
_COOKIE = "waste_audit_token"
_STATIC = Path(__file__).parent / "static"
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def thumbs_dir() -> Path:
    """Where thumbnails are cached, by the image's sha256 (never inside the served folder)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(os.environ.get("WASTE_AUDIT_CACHE", Path(base) / "waste-audit")) / "thumbs"


def create_app(root: str | Path, *, token: str | None = None,
               allowed_signers: str | None = None, hosts: tuple[str, ...] = LOOPBACK):
    """The workbench app over ``root`` (an archive or an audit folder). ``token``: required
    on every request when set. ``hosts``: the Host headers answered (a page on another
    site that points its name at 127.0.0.1 gets 400, not the audits)."""
    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.middleware.trustedhost import TrustedHostMiddleware
    from starlette.routing import Route

    bench = Workbench(root, allowed_signers)
    pages = _Pages(bench)
    routes = [
        Route("/", pages.timeline),
        Route("/static/workbench.css", pages.stylesheet),
        Route("/api/audits", pages.api_audits),
        Route("/api/audits/{entry}/items", pages.api_items),
        Route("/audits/{entry}", pages.audit),
        Route("/audits/{entry}/items", pages.items),
        Route("/audits/{entry}/items/{item_id:int}", pages.item),
        Route("/audits/{entry}/thumb/{item_id:int}", pages.thumb),
        Route("/audits/{entry}/files/{path:path}", pages.file),
        Route("/compare/{a}/{b}", pages.compare),
    ]
    allowed = [h for h in hosts if h] or ["*"]
    app = Starlette(routes=routes, middleware=[
        Middleware(TrustedHostMiddleware, allowed_hosts=allowed),
        Middleware(_Guard, token=token)],
        exception_handlers={QueryError: _refused(400), NotFound: _refused(404),
                            404: _refused(404), 405: _refused(405)})
    app.state.bench = bench
    return app


def _refused(status: int):
    from starlette.responses import PlainTextResponse

    async def handler(request, exc):
        message = getattr(exc, "message", None) or getattr(exc, "detail", None) or "refused"
        return PlainTextResponse(f"{status}: {str(message).splitlines()[0][:300]}\n",
                                 status_code=status)
    return handler


class _Guard:
    """Token check and security headers on every response (pure ASGI middleware)."""

    def __init__(self, app, token: str | None = None) -> None:
        self.app, self.token = app, token

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        from starlette.requests import Request
        from starlette.responses import PlainTextResponse, RedirectResponse

        request = Request(scope)
        set_cookie = False
        if self.token:
            given = request.headers.get("authorization", "").removeprefix("Bearer ").strip()
            given = given or request.cookies.get(_COOKIE, "")
            query = request.query_params.get("token", "")
            if query and hmac.compare_digest(query.encode(), self.token.encode()):
                set_cookie = True
            elif not (given and hmac.compare_digest(given.encode(), self.token.encode())):
                response = PlainTextResponse("401: this workbench needs its token "
                                             "(Authorization: Bearer TOKEN, or ?token=TOKEN)\n",
                                             status_code=401)
                return await _secured(response)(scope, receive, send)
        if set_cookie:  # the token leaves the address bar: kept in a cookie
            rest = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
            target = request.url.path + (f"?{urlencode(rest)}" if rest else "")
            response = RedirectResponse(target, status_code=303)
            response.set_cookie(_COOKIE, self.token, httponly=True, samesite="strict")
            return await _secured(response)(scope, receive, send)
        return await self.app(scope, receive, _with_headers(send, request.url.path,
                                                            time.perf_counter()))


def _security_headers(path: str) -> list[tuple[bytes, bytes]]:
    csp = REPORT_CSP if "/files/" in path else CSP
    out = [(b"content-security-policy", csp.encode()),
           (b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer")]
    # Pages show the archive as it is now; a thumbnail (named by content) may be kept.
    return out if "/thumb/" in path else [*out, (b"cache-control", b"no-store")]


def _with_headers(send, path: str, started: float):
    async def wrapped(message):
        if message["type"] == "http.response.start":
            # The time inside the app (what bench/bench_serve.py reads as server time).
            took = f"app;dur={1000 * (time.perf_counter() - started):.1f}".encode()
            message = {**message, "headers": [*message.get("headers", []),
                                              *_security_headers(path),
                                              (b"server-timing", took)]}
        await send(message)
    return wrapped


def _secured(response):
    for key, value in _security_headers(""):
        response.headers[key.decode()] = value.decode()
    return response


def _render(template: str, **context) -> str:
    from reports.render import _environment

    return _environment().get_template(f"serve/{template}.html.jinja2").render(**context)


class _Pages:
    """The routes' handlers (sync: Starlette runs them in its thread pool)."""

    def __init__(self, bench: Workbench) -> None:
        self.bench = bench

    def _html(self, template: str, **context):
        from starlette.responses import HTMLResponse

        return HTMLResponse(_render(template, root=str(self.bench.root), **context))

    def stylesheet(self, request):
        from starlette.responses import Response

        return Response((_STATIC / "workbench.css").read_bytes(), media_type="text/css")

    # -- the archive ----------------------------------------------------------------
    def timeline(self, request):
        from reports.workbench_views import timeline

        return self._html("timeline", **timeline(self.bench))

    def api_audits(self, request):
        from starlette.responses import JSONResponse

        from reports.workbench_views import timeline

        view = timeline(self.bench, chart=False)
        return JSONResponse({"audits": view["entries"], "verify": view["verify"],
                             "approval": view["approval"]})

    # -- one audit ------------------------------------------------------------------
    def audit(self, request):
        from reports.workbench_views import audit_view

        name = request.path_params["entry"]
        return self._html("audit", **audit_view(self.bench, name))

    def _page(self, request) -> tuple[str, list[tuple[str, str]], dict]:
        name = request.path_params["entry"]
        params = list(request.query_params.multi_items())
        return name, params, self.bench.items(name, params)

    def api_items(self, request):
        from starlette.responses import JSONResponse

        from audit.core.results import to_jsonable

        _, _, page = self._page(request)
        return JSONResponse(to_jsonable(page))

    def items(self, request):
        from reports.workbench_views import items_view

        name, params, page = self._page(request)
        return self._html("items", **items_view(self.bench, name, params, page))

    def item(self, request):
        from reports.workbench_views import item_view

        name, item_id = request.path_params["entry"], request.path_params["item_id"]
        return self._html("item", **item_view(self.bench, name, item_id))

    def thumb(self, request):
        from starlette.responses import Response

        name, item_id = request.path_params["entry"], request.path_params["item_id"]
        data = thumbnail(self.bench, name, item_id)
        return Response(data, media_type="image/webp",
                        headers={"cache-control": "private, max-age=3600"})

    def file(self, request):
        from starlette.responses import Response

        name, rel = request.path_params["entry"], request.path_params["path"]
        entry = self.bench.entry(name)
        listed = entry.manifest or {}
        if rel not in listed:
            raise NotFound(f"{rel[:80]!r} is not a file of entry {name}'s manifest")
        path = entry.folder / rel
        data = path.read_bytes() if path.is_file() else b""
        if hashlib.sha256(data).hexdigest() != listed[rel]:
            raise NotFound(f"{rel}: its sha256 is not the manifest's (the entry was changed; "
                           "run `audit archive verify`)")
        kind = {".html": "text/html", ".json": "application/json", ".png": "image/png",
                ".svg": "image/svg+xml", ".webp": "image/webp", ".jpg": "image/jpeg",
                ".csv": "text/csv", ".parquet": "application/octet-stream"}
        return Response(data, media_type=kind.get(path.suffix.lower(), "text/plain"))

    # -- two audits -----------------------------------------------------------------
    def compare(self, request):
        from reports.workbench_views import compare_view

        a, b = request.path_params["a"], request.path_params["b"]
        return self._html("compare", **compare_view(self.bench, a, b))


def thumbnail(bench: Workbench, name: str, item_id: int) -> bytes:
    """A WebP thumbnail (at most :data:`THUMB_SIDE` px) of an item's image, made from the
    file only when its sha256 is the one the item table records (and within Pillow's own
    pixel limit, which raises DecompressionBombError past it); cached by that sha256."""
    from PIL import Image, UnidentifiedImageError

    from audit.core.files import atomic_write_bytes
    from reports.workbench_views import image_path

    row = bench.item(name, item_id)
    sha = row.get("sha256")
    if not isinstance(sha, str) or len(sha) != 64:
        raise NotFound(f"item {item_id} has no recorded sha256")
    cached = thumbs_dir() / f"{sha}-{THUMB_SIDE}.webp"
    if cached.is_file():
        return cached.read_bytes()
    path = image_path(bench.entry(name), row)
    try:
        data = path.read_bytes() if path is not None else b""
    except OSError:
        data = b""
    if hashlib.sha256(data).hexdigest() != sha:
        raise NotFound(f"item {item_id}: its image is not where the audit read it, or it "
                       "changed since (sha256 differs)")
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.thumbnail((THUMB_SIDE, THUMB_SIDE))
            out = io.BytesIO()
            im.convert("RGB").save(out, "WEBP", quality=80)
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError):
        raise NotFound(f"item {item_id}: its file is not an image Pillow reads") from None
    atomic_write_bytes(cached, out.getvalue())
    return out.getvalue()


