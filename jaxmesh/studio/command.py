"""``jaxmesh studio``: the command line of the studio (its parser, start-up checks and the server's life).

Everything that can be wrong with the arguments is found before the page is
served and reported as one line with exit status 2 (the ``jaxmesh`` command's
rule): a port in use, an unreadable image, result or cohort folder, a model
file that cannot be read or whose topology does not match the mesh. The port
is bound first, so that a port in use is reported at once, not after the fit.
"""

from __future__ import annotations

import errno
import secrets
import socket
import sys
import threading
import webbrowser
from pathlib import Path

__all__ = ["DEFAULT_PORT", "Running", "add_parser", "bind", "build_studio", "run"]

DEFAULT_PORT = 8750

DESCRIPTION = """A local web page to look at a fit, drag its nodes (mouse-spring forces, paper sec. 3.1), deform
it with the operators (bulge, stretch, local scale, bend, taper, global scale; sec. 3.2) and the shape
model's modes (sec. 3.4), fit again from the current shape, and export or save a correction. SOURCE is an
image (the page opens on jm.segment of it), a result folder of 'jaxmesh segment --out DIR' or 'jaxmesh cc'
(corrections are saved beside the original as *_corrected files), or a cohort folder with measures.csv
(subjects worst first by qc_flags and confidence). Without SOURCE: the bundled MNI152 mid-sagittal slice,
copied to --out. The server listens on 127.0.0.1 unless --host is given, and reads and writes only inside
the folders given here."""


def add_parser(sub):
    """Register ``studio`` on the ``jaxmesh`` command's subparsers."""
    st = sub.add_parser("studio", help="a local web page to look at, drag, deform and correct a fit",
                        description=DESCRIPTION)
    st.add_argument("source", nargs="?", metavar="IMAGE | RESULT_DIR | COHORT_DIR",
                    help="an image, a result folder (mesh.json) or a cohort folder (measures.csv)")
    st.add_argument("--model", help="shape model file from 'jaxmesh train': mode sliders, feasibility, band")
    st.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free)")
    st.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, this machine only)")
    st.add_argument("--no-browser", action="store_true", help="do not open a browser")
    st.add_argument("--init-mask", help="for an IMAGE: a rough outline to start the fit from (default: the bundled "
                                        "MNI mean CC centred on the image)")
    st.add_argument("--image", help="for a RESULT_DIR whose mesh.json does not record its image")
    st.add_argument("--reference", help="a reference mask to draw")
    st.add_argument("--out", help="for an IMAGE: the export folder (default IMAGESTEM_studio beside the image); "
                                  "without SOURCE: where the bundled slice is copied (default ./jaxmesh-studio)")
    st.add_argument("--pixel-mm", type=float, default=None, help="pixel size, mm (default: a NIfTI's header)")
    st.add_argument("--slice", type=int, default=None, help="for volumes: slice index along --axis (default: middle)")
    st.add_argument("--axis", type=int, default=0, help="for volumes: slicing axis (default 0)")
    st.add_argument("--rot90", type=int, default=1, help="for volumes: quarter turns of the slice (default 1)")
    st.set_defaults(func=run)
    return st


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``; ValueError naming the port and the fix when it is taken."""
    if isinstance(port, bool) or not 0 <= int(port) <= 65535:
        raise ValueError(f"--port {port} is not a port number; use 1-65535, or 0 for any free port")
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)[0]
    except socket.gaierror as e:
        raise ValueError(f"--host {host!r} is not an address of this machine ({e.strerror}); use 127.0.0.1") from e
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
        sock.listen(64)
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            raise ValueError(f"port {port} on {host} is in use; pass --port with a free port, or --port 0 for any "
                             "free port") from e
        raise ValueError(f"cannot listen on {host}:{port} ({e.strerror}); pass another --host or --port") from e
    return sock


class Running:
    """The uvicorn server of a studio on a bound socket: :meth:`serve` blocks, :meth:`start` runs it in a thread."""

    def __init__(self, studio, sock: socket.socket):
        import uvicorn

        from .server import create_app

        self.sock = sock
        host, port = sock.getsockname()[:2]
        shown = f"[{host}]" if ":" in host else host
        self.token = secrets.token_urlsafe(24)  # per launch: every request must carry it (server.TrustBoundary)
        self.base = f"http://{shown}:{port}/"
        self.url = self.link("")
        config = uvicorn.Config(create_app(studio, listen_host=host, token=self.token), log_level="warning",
                                lifespan="off",
                                ws="websockets-sansio")
        self.server = uvicorn.Server(config)
        self.thread = None

    def link(self, path: str = "") -> str:
        """The URL of ``path`` (relative to the page, e.g. ``"api/state"``) with this launch's token."""
        sep = "&" if "?" in path else "?"
        return f"{self.base}{path}{sep}token={self.token}"

    def serve(self):
        """Serve until Ctrl+C (uvicorn handles the signal) or :meth:`stop`."""
        self.server.run(sockets=[self.sock])

    def start(self, timeout: float = 30.0):
        """Serve in a daemon thread; returns once the server accepts connections."""
        self.thread = threading.Thread(target=self.serve, name="jaxmesh-studio", daemon=True)
        self.thread.start()
        for _ in range(int(timeout / 0.05)):
            if self.server.started:
                return self
            self.thread.join(0.05)
        raise RuntimeError(f"the studio server did not start within {timeout} s")

    def stop(self):
        """Stop the server started by :meth:`start` and close the socket."""
        self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(10)
        self.sock.close()


def _bundled(out: Path):
    import numpy as np

    from jaxmesh import data
    from jaxmesh.io import write_mask, write_png

    image, reference, _ = data.load_mni_slice(0)
    out.mkdir(parents=True, exist_ok=True)
    img, ref = out / "mni152_x0.png", out / "mni152_x0_cc_reference.png"
    if not img.exists():
        write_png(img, np.round(np.asarray(image) * 255).astype(np.uint8))
    if not ref.exists():
        write_mask(ref, reference)
    return img, ref


def build_studio(args, *, progress=print):
    """The :class:`Studio` of parsed ``studio`` arguments (everything but the socket). Raises ValueError."""
    import jaxmesh as jm

    from .server import Studio
    from .session import Session
    from .sources import is_result_dir, open_image, open_result, order_subjects, read_cohort

    model = jm.load_model(args.model) if args.model else None
    options = dict(slice_index=args.slice, axis=args.axis, rot90=args.rot90)
    common = dict(reference=args.reference, pixel_mm=args.pixel_mm, options=options)
    roots, subjects = [], []
    for extra in (args.init_mask, args.reference, args.image):
        if extra:
            roots.append(Path(extra).resolve().parent)
    if args.source is None:
        out = Path(args.out or "jaxmesh-studio").resolve()
        img, ref = _bundled(out)
        common["reference"] = args.reference or ref
        doc = open_image(img, init_mask=args.init_mask, model=model, out=out, progress=progress, **common)
        roots.append(out)
    else:
        src = Path(args.source).expanduser()
        if not src.exists():
            raise FileNotFoundError(f"{str(src)!r} does not exist; pass an image, a result folder or a cohort folder")
        src = src.resolve()
        if src.is_dir() and (src / "measures.csv").is_file():
            subjects = order_subjects(read_cohort(src))
            first = [s for s in subjects if s.openable]
            if not first:
                raise ValueError(f"no subject of the cohort {str(src)!r} can be opened ({len(subjects)} rows, none "
                                 "with status ok and a mesh.json); check DIR/measures.csv")
            doc = open_result(first[0].folder, subject=first[0].subject, **common)
            roots.append(src)
        elif src.is_dir():
            if not is_result_dir(src):
                raise ValueError(f"{str(src)!r} is neither a result folder (mesh.json) nor a cohort folder "
                                 "(measures.csv); pass a folder written by 'jaxmesh segment' or 'jaxmesh cc', or an "
                                 "image")
            doc = open_result(src, image=args.image, **common)
            roots.append(src)
        else:
            doc = open_image(src, init_mask=args.init_mask, model=model, out=args.out, progress=progress, **common)
            roots += [src.parent, doc.dest]
    if model is not None:
        model.check_mesh(doc.mesh)
    session = Session(doc, model=model)
    progress("jaxmesh studio: compiling the interactive dynamics (drag, actuation" +
             (", modes" if model is not None else "") + ")")
    session.warm()
    return Studio(session, roots=roots, subjects=subjects, options=common)


def run(args) -> int:
    """The ``jaxmesh studio`` command: check everything, then serve until Ctrl+C."""
    import importlib.util

    missing = [m for m in ("starlette", "uvicorn") if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(f"jaxmesh studio needs {' and '.join(missing)}: pip install 'jaxmesh[studio]'")
    sock = bind(args.host, args.port)
    try:
        studio = build_studio(args)
        running = Running(studio, sock)
    except BaseException:
        sock.close()
        raise
    doc = studio.session.doc
    print(f"jaxmesh studio: {doc.title} ({doc.kind}); exports go to {doc.dest}; serving {running.url} "
          "(Ctrl+C to stop)", flush=True)
    if not args.no_browser:
        threading.Timer(0.5, webbrowser.open, args=(running.url,)).start()
    try:
        running.serve()
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    print("jaxmesh studio: stopped", file=sys.stderr)
    return 0
