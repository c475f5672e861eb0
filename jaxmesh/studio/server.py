"""The studio's web server: starlette routes and one websocket, over a :class:`Studio`.

Routes: ``/`` (the page), ``/static/...`` (its script and style, shipped in the
package), ``/api/image.png`` (the slice, 8-bit, windowed at its 0.5 and 99.5
percentiles), ``/api/state`` (what the page draws, JSON) and ``/ws``, the
websocket that carries every edit. Each websocket message is a JSON object
with a ``type`` and an optional ``id``; the server answers each with one or
more messages, the last of which carries ``re: id`` (the page keeps one
request of each kind in flight and sends only the latest pending one, so
slider moves and drag updates never queue up). A drag update runs
``jm.simulate`` for a few steps (about 1-3 ms) in the event loop; operators,
modes, fits, exports and opening a subject run in a worker thread, and a fit
sends progress messages while it runs.

Problems with a request (bad values, unstable edits, unreadable files, paths
outside the folders the studio was started with) are answered with an
``error`` message that the page shows; they never stop the server.

The trust boundary (:class:`TrustBoundary`): any web page open in the user's browser can try to reach
the studio's port, so three rules hold for every request, and a refused one gets 403 and nothing of
the subject:

- **A per-launch token**, as Jupyter has. The studio prints ``serving
  http://127.0.0.1:PORT/?token=...``; a request carries the token in its query (``?token=``), in an
  ``Authorization: token ...`` header (scripts), or in the cookie that the page receives when it is
  opened by that URL (``HttpOnly``, ``SameSite=Strict``, named after the port). Without it, even
  ``GET /api/state`` is refused.
- **Host**: the request names the studio in its ``Host`` header (``localhost``, ``127.0.0.1``,
  ``[::1]`` or the address it listens on); this stops DNS rebinding. Started with ``--host 0.0.0.0``
  (or ``::``) the studio cannot know the names it is reached by, so this rule is off there.
- **Origin**: a request whose ``Origin`` is another site's (a page on another host or port) is refused;
  a websocket before it is accepted. Browsers always send ``Origin`` on a websocket; a client that
  sends none (a script on this machine) still needs the token.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
import traceback
from pathlib import Path

import numpy as np

from .export import ExistsError, export, output_names
from .session import Session
from .sources import is_result_dir, open_image, open_result

__all__ = ["Studio", "TrustBoundary", "create_app"]

STATIC = Path(__file__).parent / "static"
log = logging.getLogger("jaxmesh.studio")


def _image_png(image) -> bytes:
    import cv2

    a = np.asarray(image, np.float64)
    lo, hi = np.percentile(a, [0.5, 99.5])
    if not hi > lo:
        lo, hi = float(a.min()), float(a.max()) if a.max() > a.min() else float(a.min()) + 1.0
    g = np.clip((a - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", g)
    if not ok:
        raise ValueError("could not encode the image as PNG")
    return buf.tobytes()


def _contours(mask) -> list:
    from skimage.measure import find_contours

    if mask is None:
        return []
    return [np.round(c - 1.0, 2).tolist() for c in find_contours(np.pad(np.asarray(mask, float), 1), 0.5)]


class Studio:
    """What one studio serves: the session, the cohort (if any) and the folders it may read and write.

    Parameters
    ----------
    session : Session
        The open document.
    roots : sequence of Path
        The folders given at start; ``open`` requests for paths outside them are refused.
    subjects : list of Subject or None
        A cohort's subjects, worst first (:func:`order_subjects`).
    options : dict
        Passed to :func:`open_result` / :func:`open_image` when another document is opened.
    """

    def __init__(self, session: Session, *, roots, subjects=None, options=None):
        self.session = session
        self.roots = [Path(r).resolve() for r in roots]
        self.subjects = list(subjects or [])
        self.options = dict(options or {})
        self.version = 0
        self.image_png = _image_png(session.doc.image)

    # -- documents -------------------------------------------------------------------------------
    def allowed(self, path) -> Path:
        """The resolved path, if it is inside a folder the studio was started with; else ValueError."""
        p = Path(path).expanduser().resolve()
        if not any(p == r or r in p.parents for r in self.roots):
            raise ValueError(f"refused: {str(p)!r} is outside the folders this studio was started with "
                             f"({', '.join(str(r) for r in self.roots)}); restart 'jaxmesh studio' on it")
        return p

    def open_document(self, *, subject=None, path=None, progress=print):
        """Open a cohort subject (by name) or a file/folder inside the roots; the old one stays on error."""
        if subject is not None:
            match = [s for s in self.subjects if s.subject == subject]
            if not match:
                raise ValueError(f"subject {subject!r} is not in this cohort")
            s = match[0]
            if not s.openable:
                raise ValueError(f"subject {s.subject!r} cannot be opened: status {s.status!r}"
                                 + (f" ({s.error})" if s.error else "") + (
                                     "" if is_result_dir(s.folder) else f"; {s.folder} holds no mesh.json"))
            doc = open_result(s.folder, subject=s.subject, **self._opts("reference", "pixel_mm", "options"))
        elif path is not None:
            p = self.allowed(path)
            if p.is_dir():
                doc = open_result(p, **self._opts("reference", "pixel_mm", "options"))
                self.allowed(doc.image_path)  # the image a result folder records must be inside the roots too
            else:
                doc = open_image(p, progress=progress, model=self.session.model,
                                 **self._opts("reference", "pixel_mm", "options"))
        else:
            raise ValueError("open needs a subject or a path")
        png = _image_png(doc.image)
        self.session.open(doc)
        self.session.warm()
        self.image_png = png
        self.version += 1

    def _opts(self, *names):
        return {k: self.options[k] for k in names if self.options.get(k) is not None}

    # -- what the page sees -------------------------------------------------------------------------
    def state(self) -> dict:
        """The session's state plus the document, topology, cohort and file names."""
        s = self.session
        out = s.state()
        doc = s.doc
        names = output_names(doc)
        out.update(
            doc=dict(title=doc.title, kind=doc.kind, image_path=str(doc.image_path), shape=list(doc.image.shape),
                     image_url=f"/api/image.png?v={self.version}", dest=str(doc.dest), suffix=doc.suffix,
                     outputs=list(names.values()), exists=[n for n in names.values() if (doc.dest / n).exists()],
                     pixel_mm=doc.pixel_mm, subject=doc.subject, opened=doc.opened,
                     reference=_contours(doc.reference),
                     original=None if doc.original is None else np.round(np.asarray(
                         doc.original.boundary_polygon(), np.float64), 3).tolist()),
            topology=s.topology(), version=self.version,
            cohort=[sub.to_json() for sub in self.subjects],
        )
        return out

    # -- the websocket's requests -----------------------------------------------------------------
    async def handle(self, msg: dict, send):
        """Answer one request (see the module docstring).

        ``send`` delivers the final answer (it carries ``re``); ``send.post``, when present, the messages
        before it (settle frames, progress), which do not.
        """
        kind = msg.get("type")
        s = self.session
        post = getattr(send, "post", send)
        run = asyncio.to_thread
        if kind == "state":
            await send(self.state())
        elif kind == "drag_start":
            s.drag_start(msg.get("node"), msg.get("reach"))
            await send(dict(type="ack"))
        elif kind == "drag":
            s.drag_to(msg.get("point"))
            await send(s.frame("drag"))
        elif kind == "release":
            s.release(bool(msg.get("plastic", True)))
            done = False
            while not done:
                t0 = time.perf_counter()
                _, speed, done = s.settle_frame()
                if not done:
                    frame = s.frame("settle")
                    frame["speed"] = speed
                    await post(frame)
                    await asyncio.sleep(max(0.0, 1 / 60 - (time.perf_counter() - t0)))
            await send(self.state())
        elif kind == "operator":
            region = await run(s.operator, dict(msg.get("params") or {}))
            out = self.state()
            out["region"] = region
            await send(out)
        elif kind == "region":
            _, _, region = s.operator_call(s.mesh, dict(msg.get("params") or {}))
            await send(dict(type="region", region=region))
        elif kind == "apply":
            s.apply()
            await send(self.state())
        elif kind == "mode":
            await run(s.mode, msg.get("key"), int(msg.get("index", 0)), msg.get("value"))
            out = self.state()
            out["sliders"] = dict(key=msg.get("key"), values=s.sliders(msg.get("key")))
            await send(out)
        elif kind == "sliders":
            await send(dict(type="sliders", key=msg.get("key"), values=s.sliders(msg.get("key"))))
        elif kind in ("undo", "redo"):
            getattr(s, kind)()
            await send(self.state())
        elif kind == "fit":
            edit = await self._with_progress(post, "fitting", s.fit, bool(msg.get("use_model", False)))
            out = self.state()
            out["fit"] = edit
            await send(out)
        elif kind == "export":
            try:
                result = await run(export, s, overwrite=bool(msg.get("overwrite", False)))
            except ExistsError as e:
                await send(dict(type="confirm", action="export", files=e.files, message=str(e)))
                return
            out = self.state()
            out["exported"] = result
            await send(out)
        elif kind == "open":
            await self._with_progress(post, "opening", self.open_document, subject=msg.get("subject"),
                                      path=msg.get("path"), progress=lambda text: None)
            await send(self.state())
        else:
            raise ValueError(f"unknown request type {kind!r}")

    async def _with_progress(self, send, what, fn, *args, **kw):
        """Run ``fn`` in a thread; a progress message when it starts and every 0.25 s until it ends
        (a fit after compilation can take less than one interval: the client still sees it start)."""
        task = asyncio.create_task(asyncio.to_thread(fn, *args, **kw))
        t0 = time.perf_counter()
        while True:
            await send(dict(type="progress", what=what, elapsed=round(time.perf_counter() - t0, 2),
                            text=f"{what}... {time.perf_counter() - t0:.1f} s"))
            done, _ = await asyncio.wait({task}, timeout=0.25)
            if done:
                return task.result()


LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")


def _host_name(netloc: str) -> str:
    """The host name of ``host[:port]`` or ``[v6]:port``, lower case."""
    netloc = netloc.strip().lower()
    if netloc.startswith("["):
        return netloc[1:netloc.find("]")] if "]" in netloc else netloc
    return netloc.rsplit(":", 1)[0] if netloc.count(":") == 1 else netloc


class TrustBoundary:
    """ASGI middleware that refuses requests from other sites and requests without the token (see the
    module docstring).

    ``listen_host`` is the address the server is bound to; its name is allowed in ``Host`` besides
    :data:`LOCAL_NAMES`, and a wildcard (``0.0.0.0``, ``::``, ``""``) turns the ``Host`` check off.
    ``token`` is the launch's secret; None turns the token rule off (for tests of the other two rules).
    """

    def __init__(self, app, listen_host: str = "127.0.0.1", token: str | None = None):
        if token is not None and (not isinstance(token, str) or len(token) < 16):
            raise ValueError(f"token {token!r} is too short to be a secret; use secrets.token_urlsafe(24)")
        self.app = app
        self.token = token
        host = _host_name(str(listen_host))
        self.any_host = host in ("", "0.0.0.0", "::")
        self.names = frozenset(LOCAL_NAMES + (host,))

    @staticmethod
    def cookie_name(scope) -> str:
        """The token cookie's name: one per port, so that two studios on one host keep their own."""
        server = scope.get("server") or ("", 0)
        return f"jaxmesh-studio-{server[1]}"

    def _given(self, scope, headers) -> tuple[str | None, bool]:
        """The token a request carries, and whether it came in the query (the page's first load)."""
        from urllib.parse import parse_qs

        query = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token")
        if query:
            return query[-1], True
        auth = headers.get("authorization", "")
        if auth.lower().startswith("token "):
            return auth[6:].strip(), False
        name = self.cookie_name(scope)
        for part in headers.get("cookie", "").split(";"):
            key, _, value = part.strip().partition("=")
            if key == name:
                return value, False
        return None, False

    def refusal(self, scope) -> str | None:
        """Why the request of ``scope`` is refused, or None."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        host = headers.get("host", "")
        if not self.any_host and _host_name(host) not in self.names:
            return f"Host {host!r} is not this studio's"
        origin = headers.get("origin")
        if origin is not None:
            scheme, sep, netloc = origin.partition("://")
            if not sep or scheme.lower() not in ("http", "https") or netloc.lower() != host.lower():
                return f"Origin {origin!r} is another site's"
        if self.token is not None:
            given, _ = self._given(scope, headers)
            if given is None:
                return "no token: open the URL that 'jaxmesh studio' printed (it ends in ?token=...)"
            if not hmac.compare_digest(given.encode("utf-8", "replace"), self.token.encode()):
                return "wrong token: open the URL that 'jaxmesh studio' printed for this launch"
        return None

    async def __call__(self, scope, receive, send):
        why = self.refusal(scope) if scope["type"] in ("http", "websocket") else None
        if why is None:
            if scope["type"] == "http" and self.token is not None:
                headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
                if self._given(scope, headers)[1]:  # opened by the printed URL: the page keeps the token
                    cookie = (f"{self.cookie_name(scope)}={self.token}; Path=/; HttpOnly; SameSite=Strict").encode()

                    async def send_with_cookie(message, send=send):
                        if message["type"] == "http.response.start":
                            message = {**message, "headers": [*message.get("headers", ()), (b"set-cookie", cookie)]}
                        await send(message)

                    return await self.app(scope, receive, send_with_cookie)
            return await self.app(scope, receive, send)
        log.warning("studio refused a %s request to %s: %s", scope["type"], scope.get("path", "?"), why)
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})  # before accept: the handshake gets 403
            return
        body = f"refused: {why}\n".encode()
        await send({"type": "http.response.start", "status": 403,
                    "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


def create_app(studio: Studio, *, listen_host: str = "127.0.0.1", token: str | None = None):
    """The starlette application serving ``studio`` behind :class:`TrustBoundary` (``listen_host``: the
    address the server is bound to; ``token``: the launch's secret, which every request must carry)."""
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocketDisconnect

    async def index(request):
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def image(request):
        return Response(studio.image_png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def state(request):
        return JSONResponse(await asyncio.to_thread(studio.state))

    lock = asyncio.Lock()  # one request at a time, from any connection, without blocking the event loop

    async def ws_endpoint(ws):
        await ws.accept()

        async def send(obj):
            await ws.send_json(obj)

        await send(await asyncio.to_thread(studio.state))  # waits in a thread if an edit holds the session
        while True:
            try:
                msg = await ws.receive_json()
            except WebSocketDisconnect:
                return
            except ValueError:
                await send(dict(type="error", message="a request was not valid JSON"))
                continue
            if not isinstance(msg, dict):
                await send(dict(type="error", message="a request must be a JSON object with a 'type'"))
                continue
            async with lock:
                async def final(obj, msg=msg):
                    await send({**obj, "re": msg.get("id")})

                final.post = send
                try:
                    await studio.handle(msg, final)
                except WebSocketDisconnect:
                    return
                except (ValueError, KeyError, TypeError, OSError, FloatingPointError) as e:
                    text = str(e).splitlines()[0] if str(e) else type(e).__name__
                    await send(dict(type="error", message=text, request=msg.get("type"), re=msg.get("id")))
                except Exception as e:  # noqa: BLE001 - the server keeps serving; the page shows it
                    log.error("studio request %r failed:\n%s", msg.get("type"), traceback.format_exc())
                    await send(dict(type="error", message=f"internal error in {msg.get('type')}: {e!r}",
                                    request=msg.get("type"), re=msg.get("id")))

    routes = [Route("/", index), Route("/api/image.png", image), Route("/api/state", state),
              WebSocketRoute("/ws", ws_endpoint), Mount("/static", StaticFiles(directory=STATIC), name="static")]
    return TrustBoundary(Starlette(routes=routes), listen_host, token)

