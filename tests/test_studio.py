"""jaxmesh studio, tested in a real Chromium (Playwright driving the system browser) and on the command line.

The browser is Debian's ``chromium`` (``.ci/run`` installs it as root; ``JAXMESH_CHROMIUM`` names another
one). Under ``CI=true`` a missing browser fails these tests; elsewhere they are skipped with the reason.
The servers run in this process (so the compiled fits are shared and ``jax_log_compiles`` can watch a
drag); one test runs the real ``python -m jaxmesh studio`` in a subprocess. With ``JAXMESH_STUDIO_RESULTS=1``
the screenshots, the drag frames and the measured drag rate are also written to results/studio/.
"""

import hashlib
import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxmesh as jm
from jaxmesh import data
from jaxmesh.cli import build_parser, main
from jaxmesh.io import read_image, write_mask, write_png
from jaxmesh.metrics import dice

CHROMIUM = os.environ.get("JAXMESH_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--no-first-run", "--disable-sync", "--disable-dev-shm-usage"]
RESULTS = Path(__file__).resolve().parents[1] / "results" / "studio"
WRITE_RESULTS = os.environ.get("JAXMESH_STUDIO_RESULTS") == "1"
VIEWPORT = {"width": 1280, "height": 800}
LONG = 300_000  # ms: a fit that compiles on a busy 2-core machine


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _keep(src, name):
    """Copy a figure made by a test to results/studio/ when asked (JAXMESH_STUDIO_RESULTS=1)."""
    if WRITE_RESULTS:
        RESULTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, RESULTS / name)


# ------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        msg = (f"no Chromium at {CHROMIUM!r}: install it (apt-get install chromium chromium-driver, as .ci/run does) "
               "or set JAXMESH_CHROMIUM")
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The bundled MNI152 x = 0 slice as a PNG, its CC reference, an init mask from another slice, a model."""
    d = tmp_path_factory.mktemp("studio_inputs")
    img, ref, _ = data.load_mni_slice(0)
    write_png(d / "mni0.png", np.round(img * 255).astype(np.uint8))
    write_mask(d / "mni0_ref.png", ref)
    write_mask(d / "init.png", jm.transform_mask(data.load_mni_slice(6)[1], translation=(-3.0, 4.0), angle=0.05))
    model = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1]) for x in range(1, 7)])
    model.save(d / "model_x1-6.npz")
    small = jm.ShapeModel.fit([jm.mesh_from_mask(data.load_mni_slice(x)[1], n_medial=20) for x in range(1, 5)])
    small.save(d / "model_n20.npz")
    return d


def _studio(argv):
    from jaxmesh.studio.command import Running, bind, build_studio

    args = build_parser().parse_args(["studio", *argv, "--port", "0", "--no-browser"])
    studio = build_studio(args, progress=lambda text: None)
    return studio, Running(studio, bind("127.0.0.1", 0)).start()


@pytest.fixture(scope="module")
def image_studio(files, tmp_path_factory):
    out = tmp_path_factory.mktemp("studio_out") / "export"
    studio, running = _studio([str(files / "mni0.png"), "--reference", str(files / "mni0_ref.png"),
                               "--out", str(out)])
    yield studio, running
    running.stop()


@pytest.fixture(scope="module")
def result_dir(files, tmp_path_factory):
    out = tmp_path_factory.mktemp("studio_result") / "seg"
    assert main(["segment", "--image", str(files / "mni0.png"), "--init-mask", str(files / "init.png"),
                 "--out", str(out)]) == 0
    return out


def _page(browser, url):
    page = browser.new_page(viewport=VIEWPORT)
    page.problems = []
    page.on("pageerror", lambda e: page.problems.append(str(e)))
    page.on("console", lambda m: page.problems.append(m.text) if m.type == "error" else None)
    page.goto(url)
    page.wait_for_function("window.studio && window.studio.ready", timeout=60_000)
    return page


def _history(page):
    return page.evaluate("window.studio.state.history")


def _at(page):
    """The number (1-based) of the current history entry."""
    return page.evaluate("window.studio.state.history.index") + 1


def _wait_edit(page, n, prefix, timeout=60_000):
    """Wait until the current history entry is number ``n`` (1-based) and its label starts with ``prefix``."""
    page.wait_for_function(f"window.studio.state.history.index === {n - 1} && window.studio.state.history.edits"
                           f"[{n - 1}].startsWith({json.dumps(prefix)})", timeout=timeout)


def _x(studio):
    return np.asarray(studio.session.mesh.x, np.float64)


def _node_center(page, node):
    box = page.locator(f"#nodes circle[data-node='{node}']").bounding_box()
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def _screen_per_px(page, studio):
    """Screen pixels per image pixel of the view (from two nodes' drawn and true positions)."""
    x = _x(studio)
    a, b = 0, int(np.argmax(np.linalg.norm(x - x[0], axis=1)))
    pa, pb = np.array(_node_center(page, a)), np.array(_node_center(page, b))
    return float(np.linalg.norm(pb - pa) / np.linalg.norm(x[b] - x[a]))


def _drag(page, node, d_screen, *, steps=20, frames=None):
    x0, y0 = _node_center(page, node)
    page.mouse.move(x0, y0)
    page.mouse.down()
    for k in range(1, steps + 1):
        page.mouse.move(x0 + d_screen[0] * k / steps, y0 + d_screen[1] * k / steps)
        page.wait_for_timeout(25)
        if frames is not None and k % 4 == 0:
            frames.append(page.screenshot())
    page.wait_for_timeout(500)
    if frames is not None:
        frames.append(page.screenshot())
    page.mouse.up()


# ------------------------------------------------------------------------------------------- the page
def test_page_opens_on_the_fit_at_1280x800(browser, image_studio, files, tmp_path):
    studio, running = image_studio
    page = _page(browser, running.url)
    assert page.locator("#nodes circle").count() == 90
    drawn = page.evaluate("Array.from(document.querySelectorAll('#springs path:not(.hl)')).map(p => "
                          "(p.getAttribute('d').match(/M/g) || []).length)")
    assert sum(drawn) == int(studio.session.mesh.n_springs) and len(drawn) == 6  # every spring, by kind
    assert len(page.get_attribute("#contour", "d")) > 100
    assert page.locator("#reference path").count() >= 1
    assert page.inner_text("#doc-kind") == "new fit"
    assert studio.session.doc.opened["fit"] == "dynamic"
    # every control is on screen at 1280 x 800, and the view gets most of it
    for sel in ("#export", "#fit", "#undo", "#op-amp", "#m-area"):
        box = page.locator(sel).bounding_box()
        assert box and box["y"] + box["height"] <= VIEWPORT["height"] and box["x"] + box["width"] <= VIEWPORT["width"]
    view = page.locator("#view").bounding_box()
    assert view["width"] >= 850 and view["height"] >= 700
    assert page.evaluate("document.documentElement.scrollHeight <= innerHeight && "
                         "document.documentElement.scrollWidth <= innerWidth")  # no page scrollbars
    page.screenshot(path=tmp_path / "studio_image.png")
    _keep(tmp_path / "studio_image.png", "studio_image.png")
    assert not page.problems, page.problems
    page.close()


def test_drag_moves_the_node_locally_relaxes_and_never_recompiles(browser, image_studio, tmp_path, caplog):
    studio, running = image_studio
    page = _page(browser, running.url)
    n0 = _at(page)
    node = int(studio.session.mesh.left[10])
    before = _x(studio)
    far = int(np.argmax(np.linalg.norm(before - before[node], axis=1)))
    scale = _screen_per_px(page, studio)
    shown0 = np.array(_node_center(page, node))
    frames = []
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            caplog.clear()
            _drag(page, node, (0.0, -10.0 * scale), frames=frames)   # 10 image px up
            _wait_edit(page, n0 + 1, "drag left 10")
        compiles = [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()]
    finally:
        jax.config.update("jax_log_compiles", False)
    assert not compiles, compiles  # fixed shapes: the whole drag and the settling run one compiled program
    after = _x(studio)
    moved = before[node] - after[node]
    assert moved[0] > 4.0 and abs(moved[1]) < 2.0, moved  # up, toward the mouse
    assert np.linalg.norm(after[far] - before[far]) < 0.5  # the anchor: the far end stays
    # relaxed: at rest with the dragged shape (plastic release), nothing moves any more
    mesh = studio.session.mesh
    again = jm.simulate(mesh, dt=studio.session.dt, steps=200, kv=1.0)
    assert float(np.max(np.abs(np.asarray(again.x) - np.asarray(mesh.x)))) < 0.05
    shown = np.array(_node_center(page, node))  # the page drew the new position
    np.testing.assert_allclose(shown - shown0, [-moved[1] * scale, -moved[0] * scale], atol=2.0)
    stats = page.evaluate("window.studio.stats")
    rate = stats["drags"][-1]["rate"]
    print(f"\njaxmesh studio drag: {rate:.1f} mesh updates/s ({stats['drags'][-1]['updates']} updates in "
          f"{stats['drags'][-1]['seconds']:.2f} s, server-side jm.simulate, {studio.session.mesh.n_nodes} nodes, "
          f"{os.cpu_count()} CPUs)")
    assert stats["drags"][-1]["updates"] >= 10
    for i, png in enumerate(frames):
        (tmp_path / f"drag_{i + 1}.png").write_bytes(png)
    _drag_gif(frames, page, tmp_path)
    if WRITE_RESULTS:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "drag_rate.json").write_text(json.dumps(dict(
            updates_per_s=round(rate, 1), updates=stats["drags"][-1]["updates"],
            seconds=round(stats["drags"][-1]["seconds"], 2), nodes=int(studio.session.mesh.n_nodes),
            cpus=os.cpu_count(), physics="server: jm.simulate (paper eq. 4), 8 steps per update"), indent=1))
    # elastic release: the springs pull the mesh back to its rest shape
    page.check("input[name=release][value=elastic]")
    _drag(page, node, (8.0 * scale, 0.0), steps=10)
    _wait_edit(page, n0 + 2, "drag left 10")
    m = studio.session.mesh
    assert float(np.max(np.abs(np.asarray(m.lengths()) - np.asarray(m.rest)))) < 0.05
    page.check("input[name=release][value=plastic]")
    assert not page.problems, page.problems
    page.close()


def _drag_gif(frames, page, tmp_path):
    """Frames of the drag, cropped to the mesh, as PNGs and one GIF (results/studio/ on request)."""
    import io

    from PIL import Image

    box = page.locator("#contour").bounding_box()
    pad = 60
    crop = (int(box["x"] - pad), int(box["y"] - pad), int(box["x"] + box["width"] + pad),
            int(box["y"] + box["height"] + pad))
    images = [Image.open(io.BytesIO(f)).convert("RGB").crop(crop) for f in frames]
    for i, im in enumerate(images):
        im.save(tmp_path / f"drag_frame_{i + 1}.png")
        _keep(tmp_path / f"drag_frame_{i + 1}.png", f"drag_frame_{i + 1}.png")
    images[0].save(tmp_path / "drag.gif", save_all=True, append_images=images[1:], duration=180, loop=0)
    _keep(tmp_path / "drag.gif", "drag.gif")


def test_operators_change_the_shape_and_measures_and_undo_redo(browser, image_studio):
    studio, running = image_studio
    page = _page(browser, running.url)
    n0 = _at(page)
    x0 = _x(studio)
    area0 = float(page.evaluate("window.studio.state.measures.area_px2"))
    page.keyboard.press("b")
    page.locator("#op-at").fill("0.45")
    page.locator("#op-radius").fill("20")
    page.wait_for_function("document.querySelector('#region').getAttribute('r') === '20'")
    page.locator("#op-amp").fill("0.6")  # K = 2^0.6 = 1.52
    _wait_edit(page, n0 + 1, "bulge K=1.52")
    x1 = _x(studio)
    area1 = float(page.evaluate("window.studio.state.measures.area_px2"))
    assert np.max(np.linalg.norm(x1 - x0, axis=1)) > 1.0
    assert area1 > area0 * 1.03, (area0, area1)
    assert page.inner_text("#m-area-d").startswith("+")
    page.locator("#op-amp").fill("0.8")  # the same edit, coalesced
    _wait_edit(page, n0 + 1, "bulge K=1.74")
    page.keyboard.press("u")
    _wait_edit(page, n0, studio.session.state()["history"]["edits"][n0 - 1])
    np.testing.assert_allclose(_x(studio), x0, atol=1e-9)
    assert page.input_value("#op-amp") == "0"  # the sliders start again after an undo
    page.keyboard.press("Control+Shift+Z")
    _wait_edit(page, n0 + 1, "bulge K=1.74")
    page.keyboard.press("Control+z")
    _wait_edit(page, n0, studio.session.state()["history"]["edits"][n0 - 1])
    # the other operators and global scale
    for key, slider, value, label in (("s", "#op-amp", "0.5", "stretch"), ("l", "#op-amp", "-0.4", "local_scale"),
                                      ("d", "#op-amp", "0.3", "bend"), ("t", "#op-amp", "0.5", "taper"),
                                      ("g", "#op-factor", "0.1", "scale x1.11")):
        n = _at(page)
        page.keyboard.press(key)
        page.locator(slider).fill(value)
        _wait_edit(page, n + 1, label)
    length = page.evaluate("window.studio.state.measures.medial_length_px")
    prev = studio.session.measures(studio.session.entries[studio.session.i - 1].mesh)["medial_length_px"]
    assert abs(length / prev - np.exp(0.1)) < 0.01, (length, prev)  # global scale r = S r (sec. 3.3)
    for _ in range(5):
        page.keyboard.press("u")
    _wait_edit(page, n0, studio.session.state()["history"]["edits"][n0 - 1])
    np.testing.assert_allclose(_x(studio), x0, atol=1e-9)
    assert not page.problems, page.problems
    page.close()


def test_fit_from_here(browser, image_studio):
    studio, running = image_studio
    page = _page(browser, running.url)
    n0 = _at(page)
    page.keyboard.press("b")
    page.locator("#op-amp").fill("0.7")
    _wait_edit(page, n0 + 1, "bulge")
    x_edit = _x(studio)
    page.click("#fit")
    _wait_edit(page, n0 + 2, "fit (dynamic)", timeout=LONG)
    fit = page.evaluate("window.studio.lastFit")
    assert page.evaluate("window.studio.progress.length") > 0  # progress when it started (and every 0.25 s)
    assert [s["stage"] for s in fit["stages"]][:2] == ["pose grid", "pose dynamics"]
    assert "fit: dynamic" in page.inner_text("#fit-progress")
    x_fit = _x(studio)
    assert np.max(np.linalg.norm(x_fit - x_edit, axis=1)) > 1.0  # the image pulled the bulge back in
    ref = data.load_mni_slice(0)[1]
    assert dice(jm.rasterize(studio.session.mesh, ref.shape), ref) > 0.9
    assert not page.problems, page.problems
    page.close()


def test_export_writes_valid_files_and_asks_before_replacing(browser, image_studio, files):
    studio, running = image_studio
    page = _page(browser, running.url)
    dest = studio.session.doc.dest
    page.keyboard.press("e")
    page.wait_for_function("window.studio.exports === 1")
    names = ["mask.png", "mesh.json", "measures.json", "overlay.png", "edits.json"]
    assert sorted(Path(f).name for f in page.evaluate("window.studio.lastExport.files")) == sorted(names)
    mesh = jm.load_mesh(dest / "mesh.json")
    mask = read_image(dest / "mask.png")
    assert mask.shape == (189, 233) and set(np.unique(mask)) == {0.0, 255.0}
    np.testing.assert_array_equal(mask > 0, np.asarray(jm.rasterize(mesh, mask.shape)))
    meta = json.loads((dest / "mesh.json").read_text())["meta"]
    assert meta["image_path"] == str((files / "mni0.png").resolve()) and meta["edits"][0]["op"] == "open"
    measures = json.loads((dest / "measures.json").read_text())  # jm.measure's keys, as every command writes
    live = page.evaluate("window.studio.state.measures")
    morph = page.evaluate("window.studio.state.morphometry")
    assert abs(measures["area_mm2"] - morph["area_mm2"]) < 1e-6 and measures["area_mm2"] > 500
    assert abs(measures["area_mm2"] - live["area_px2"]) < 0.01 * live["area_px2"]  # both the mesh's polygon area
    assert len(measures["thickness_mm"]) == 100 and len(measures["subdivisions"]["witelson"]) == 5
    assert page.locator("#subdivisions").inner_text().startswith("Witelson")
    edits = json.loads((dest / "edits.json").read_text())
    assert edits["format"] == "jaxmesh.studio.edits" and edits["edits"] == meta["edits"]
    overlay = read_image(dest / "overlay.png")
    assert overlay.ndim == 2 and overlay.std() > 10
    stamp = {n: _sha(dest / n) for n in names}
    # again: the page asks; Cancel writes nothing, Replace writes the current shape
    page.keyboard.press("b")
    page.locator("#op-amp").fill("0.4")
    page.wait_for_function("window.studio.state.history.edits.at(-1).startsWith('bulge')")
    page.click("#export")
    page.wait_for_selector("#dialog:not([hidden])")
    assert "exist" in page.inner_text("#dialog-text")
    page.click("#dialog-cancel")
    assert {n: _sha(dest / n) for n in names} == stamp
    page.click("#export")
    page.wait_for_selector("#dialog:not([hidden])")
    page.click("#dialog-ok")
    page.wait_for_function("window.studio.exports === 2")
    assert _sha(dest / "mesh.json") != stamp["mesh.json"]
    assert json.loads((dest / "edits.json").read_text())["edits"][-1]["op"] == "bulge"
    assert not page.problems, page.problems
    page.close()


def test_without_a_source_it_opens_the_bundled_slice(tmp_path):
    from jaxmesh.studio.command import build_studio

    out = tmp_path / "studio"
    studio = build_studio(build_parser().parse_args(["studio", "--out", str(out), "--no-browser"]),
                          progress=lambda text: None)
    doc = studio.session.doc
    assert doc.image_path == out / "mni152_x0.png" and doc.dest == out and doc.reference is not None
    np.testing.assert_allclose(read_image(doc.image_path) / 255.0, data.load_mni_slice(0)[0], atol=1e-6)
    assert dice(jm.rasterize(doc.mesh, doc.image.shape), doc.reference) > 0.9
    assert studio.allowed(out / "x.png") == out / "x.png"
    with pytest.raises(ValueError, match="refused"):
        studio.allowed(tmp_path)


def test_refuses_paths_outside_its_folders_and_bad_requests(browser, image_studio):
    studio, running = image_studio
    assert running.sock.getsockname()[0] == "127.0.0.1"
    page = _page(browser, running.url)
    page.evaluate("window.studioOpen('/etc')")
    page.wait_for_function("window.studio.errors.length > 0")
    assert "refused" in page.inner_text("#banner-text") and "outside the folders" in page.inner_text("#banner-text")
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(running.link("static/..%2f..%2f..%2fcli.py"))
    assert e.value.code == 404
    reply = page.evaluate("""() => new Promise((ok) => {
        const ws = new WebSocket(`ws://${location.host}/ws`);
        ws.onmessage = (ev) => { const m = JSON.parse(ev.data);
            if (m.type === 'state') ws.send(JSON.stringify({type: 'operator', id: 7, params: {op: 'squash'}}));
            else { ok(m); ws.close(); } };
    })""")
    assert reply["type"] == "error" and "squash" in reply["message"] and reply["re"] == 7
    assert not [p for p in page.problems if "squash" not in p], page.problems
    page.close()


def test_other_sites_cannot_reach_the_studio(browser, image_studio):
    """The trust boundary: a page of another site open in the same browser cannot open the websocket or
    read the state (its Origin is refused, and it has no token); a request without this launch's token
    gets 403 and nothing of the subject, as does one whose Host is not the studio's (DNS rebinding); the
    studio's own page (opened by the printed URL) and a local script with the token still work."""
    import websockets
    from websockets.sync.client import connect

    studio, running = image_studio
    port = running.sock.getsockname()[1]
    assert running.url == f"http://127.0.0.1:{port}/?token={running.token}" and len(running.token) >= 24
    page = browser.new_page(viewport=VIEWPORT)
    # another site on this machine: a server on another port is another origin
    import http.server
    import threading

    class Other(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = b"<html><body>another site</body></html>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Other)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    page.goto(f"http://127.0.0.1:{other.server_address[1]}/")
    got = page.evaluate("""(port) => new Promise((ok) => {
        const ws = new WebSocket(`ws://127.0.0.1:${port}/ws`);
        ws.onmessage = (ev) => { ok({got: JSON.parse(ev.data).type}); ws.close(); };
        ws.onclose = (ev) => ok({closed: ev.code});
        setTimeout(() => ok({timeout: true}), 20000);
    })""", port)
    assert got == {"closed": 1006}, got  # refused in the handshake: nothing received
    read = page.evaluate("""(port) => fetch(`http://127.0.0.1:${port}/api/state`, {mode: 'no-cors'})
        .then((r) => ({status: r.status, type: r.type})).catch((e) => ({failed: String(e)}))""", port)
    assert read.get("type") == "opaque" or "failed" in read, read  # nothing of the subject reaches the page
    page.close()
    other.shutdown()
    # the browser, on the studio's own origin but without the token: refused
    page = browser.new_page(viewport=VIEWPORT)
    answer = page.goto(running.base)
    assert answer.status == 403 and "token" in page.inner_text("body")
    page.close()
    # opened by the printed URL, the page keeps the token in its cookie: the state and the websocket work
    page = _page(browser, running.url)
    assert page.evaluate("() => fetch('/api/state').then((r) => r.status)") == 200
    page.close()

    def first_message(headers, query=f"?token={running.token}"):
        with connect(f"ws://127.0.0.1:{port}/ws{query}", additional_headers=headers, open_timeout=20) as ws:
            return json.loads(ws.recv(timeout=20))["type"]

    for headers, query in (({"Origin": "http://evil.example"}, f"?token={running.token}"),
                           ({}, ""), ({}, "?token=guessed-" + "x" * 24)):
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            first_message(headers, query)
        assert e.value.response.status_code == 403
    assert first_message({"Origin": f"http://127.0.0.1:{port}"}) == "state"
    assert first_message({}) == "state"  # no Origin: not a browser, a script on this machine with the token
    assert first_message({"Authorization": f"token {running.token}"}, "") == "state"

    for url, headers in ((running.base + "api/state", {}),
                         (running.base + "api/image.png", {}),
                         (running.base + "static/studio.js", {}),
                         (running.base + "api/state?token=wrong", {}),
                         (running.link("api/state"), {"Host": f"evil.example:{port}"})):
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(urllib.request.Request(url, headers=headers))
        assert e.value.code == 403 and b"springs" not in e.value.read(), url
    for host in (f"localhost:{port}", f"127.0.0.1:{port}"):
        ok = urllib.request.urlopen(urllib.request.Request(running.link("api/state"), headers={"Host": host}))
        assert ok.status == 200 and "springs" in json.loads(ok.read())["topology"]


def test_trust_boundary_rules():
    from jaxmesh.studio.server import TrustBoundary

    def scope(kind, host, origin=None, query=b"", **extra):
        headers = [(b"host", host.encode())] + ([(b"origin", origin.encode())] if origin else [])
        headers += [(k.encode(), v.encode()) for k, v in extra.items()]
        return {"type": kind, "headers": headers, "query_string": query, "server": ("127.0.0.1", 8765)}

    local = TrustBoundary(None, "127.0.0.1")
    assert local.refusal(scope("http", "127.0.0.1:8765")) is None
    assert local.refusal(scope("http", "localhost:8765")) is None
    assert local.refusal(scope("http", "[::1]:8765")) is None
    assert "Host 'attacker.example:8765'" in local.refusal(scope("http", "attacker.example:8765"))
    assert local.refusal(scope("websocket", "localhost:8765", "http://localhost:8765")) is None
    assert "Origin 'http://localhost:9999'" in local.refusal(scope("websocket", "localhost:8765",
                                                                     "http://localhost:9999"))
    assert "another site's" in local.refusal(scope("websocket", "localhost:8765", "null"))
    named = TrustBoundary(None, "10.1.2.3")
    assert named.refusal(scope("http", "10.1.2.3:8765")) is None and named.refusal(scope("http", "x.y:1"))
    anywhere = TrustBoundary(None, "0.0.0.0")
    assert anywhere.refusal(scope("http", "my-workstation:8765")) is None
    assert anywhere.refusal(scope("websocket", "my-workstation:8765", "http://evil.example"))
    assert "another site's" in local.refusal(scope("http", "localhost:8765", "http://evil.example"))
    # the token: in the query, an Authorization header or the port's cookie; compared in constant time
    secret = "s" * 32
    guarded = TrustBoundary(None, "127.0.0.1", secret)
    assert "no token" in guarded.refusal(scope("http", "127.0.0.1:8765"))
    assert "wrong token" in guarded.refusal(scope("http", "127.0.0.1:8765", query=b"token=" + b"t" * 32))
    assert guarded.refusal(scope("http", "127.0.0.1:8765", query=b"v=3&token=" + secret.encode())) is None
    assert guarded.refusal(scope("websocket", "127.0.0.1:8765", authorization=f"token {secret}")) is None
    assert guarded.refusal(scope("http", "127.0.0.1:8765", cookie=f"a=1; jaxmesh-studio-8765={secret}")) is None
    assert "no token" in guarded.refusal(scope("http", "127.0.0.1:8765", cookie=f"jaxmesh-studio-9999={secret}"))
    assert "Origin" in guarded.refusal(scope("websocket", "127.0.0.1:8765", "http://evil.example",
                                             query=b"token=" + secret.encode()))
    with pytest.raises(ValueError, match="too short"):
        TrustBoundary(None, "127.0.0.1", "abc")


# ------------------------------------------------------------------------------------------- result folders
@pytest.fixture(scope="module")
def result_studio(files, result_dir):
    studio, running = _studio([str(result_dir), "--model", str(files / "model_x1-6.npz")])
    yield studio, running
    running.stop()


@pytest.fixture(scope="module")
def mask_mesh_studio(files, tmp_path_factory):
    """The x = 3 mm slice's CC reference meshed by 'jaxmesh mesh' (a mesh.json without the image's path, so
    --image is needed), with the model of x = 1..6: a training sample, inside the feasibility bound."""
    d = tmp_path_factory.mktemp("studio_mesh")
    img, ref, _ = data.load_mni_slice(3)
    write_png(d / "mni3.png", np.round(img * 255).astype(np.uint8))
    write_mask(d / "mni3_ref.png", ref)
    assert main(["mesh", "--mask", str(d / "mni3_ref.png"), "--out", str(d / "mesh3")]) == 0
    studio, running = _studio([str(d / "mesh3"), "--image", str(d / "mni3.png"), "--model",
                               str(files / "model_x1-6.npz")])
    yield studio, running
    running.stop()


def _regions(page):
    return page.evaluate("Array.from(document.querySelectorAll('#mode-region option')).map(o => o.text)")


def _pick(page, label):
    page.select_option("#mode-level", "0")
    page.select_option("#mode-region", index=[i for i, t in enumerate(_regions(page)) if t.startswith(label)][0])


def test_mode_sliders_change_the_shape_clamp_at_3_sd_and_warn_past_the_bound(browser, mask_mesh_studio, tmp_path):
    studio, running = mask_mesh_studio
    page = _page(browser, running.url)
    assert page.locator("#modes-on").is_visible() and page.locator("#band").get_attribute("d")  # population band
    _pick(page, "thickness left")  # level 0, whole-axis left thickness, mode 1 to +2.5 sd
    x0, m0 = _x(studio), page.evaluate("window.studio.state.measures")
    f0 = page.evaluate("window.studio.state.model.feasibility")
    assert not f0["warn"] and "feasible" in page.inner_text("#feasibility"), f0
    page.locator("#mode-0").fill("2.5")
    _wait_edit(page, 2, "mode TL 0+30")
    assert np.max(np.linalg.norm(_x(studio) - x0, axis=1)) > 1.0
    m1 = page.evaluate("window.studio.state.measures")
    assert m1["area_px2"] > 1.02 * m0["area_px2"] and m1["thickness_mean_px"] > m0["thickness_mean_px"]
    page.wait_for_function("document.querySelector('#mode-0-v').textContent.startsWith('+2.5')")
    assert page.evaluate("window.studio.state.model.feasibility.d") > f0["d"]
    # clamped at +-3 sd: a request for +40 sd (from another connection) gets +3
    page.evaluate("""() => { const ws = new WebSocket(`ws://${location.host}/ws`); ws.onmessage = (ev) => {
        const m = JSON.parse(ev.data);
        if (m.re === 1) window._clamped = m.sliders.values;
        else ws.send(JSON.stringify({type: 'mode', key: ['S', 0, 29], index: 1, value: 40, id: 1})); }; }""")
    page.wait_for_function("window._clamped !== undefined")
    assert abs(page.evaluate("window._clamped[1]") - 3.0) < 1e-3
    page.reload()
    page.wait_for_function("window.studio && window.studio.ready")
    _pick(page, "stretch")
    page.wait_for_function("document.querySelector('#mode-1-v').textContent.startsWith('+3.00')")
    assert page.input_value("#mode-1") == "3"
    assert _history(page)["length"] == 3
    for label in ("bend", "thickness right", "stretch"):
        _pick(page, label)
        for j in range(3):
            page.locator(f"#mode-{j}").fill("3")
            page.wait_for_function(f"document.querySelector('#mode-{j}-v').textContent.startsWith('+3.00')")
    page.wait_for_function("window.studio.idle()", timeout=60_000)
    assert page.evaluate("window.studio.state.model.feasibility.warn")
    assert "past the bound" in page.inner_text("#feasibility")
    assert _history(page)["length"] == 6  # the moves of one region coalesce into one edit
    _pick(page, "thickness left")
    page.keyboard.press("b")
    page.locator("#op-at").fill("0.3")  # a region drawn, for the screenshot
    page.wait_for_function("document.querySelector('#region').getAttribute('visibility') === 'visible'")
    page.screenshot(path=tmp_path / "studio.png")
    _keep(tmp_path / "studio.png", "studio.png")
    for _ in range(5):
        page.keyboard.press("u")
    page.wait_for_function("window.studio.idle()")
    assert _history(page)["index"] == 0, (_history(page), page.evaluate("window.studio.errors"))
    np.testing.assert_allclose(_x(studio), x0, atol=1e-9)
    assert not page.problems, page.problems
    page.close()


def test_result_folder_and_a_correction_beside_the_original(browser, result_studio, result_dir):
    studio, running = result_studio
    originals = {p.name: _sha(p) for p in result_dir.iterdir()}
    assert sorted(originals) == ["mask.png", "measures.json", "mesh.json", "overlay.png"]
    page = _page(browser, running.url)
    assert page.inner_text("#doc-kind") == "correcting a result"
    assert page.inner_text("#export") == "Save correction"
    assert len(page.get_attribute("#original", "d")) > 100  # the original fit, dashed
    assert "Mahalanobis D" in page.inner_text("#feasibility")
    # a drag, then save the correction
    scale = _screen_per_px(page, studio)
    _drag(page, int(studio.session.mesh.right[15]), (0.0, 6.0 * scale), steps=10)
    _wait_edit(page, 2, "drag right 15")
    page.keyboard.press("Control+s")
    page.wait_for_function("window.studio.lastExport !== null")
    assert {p.name: _sha(p) for p in result_dir.iterdir() if p.name in originals} == originals  # untouched
    corrected = {p.name for p in result_dir.iterdir()} - set(originals)
    assert corrected == {"mask_corrected.png", "mesh_corrected.json", "measures_corrected.json",
                         "overlay_corrected.png", "edits_corrected.json"}
    record = json.loads((result_dir / "edits_corrected.json").read_text())
    assert [e["op"] for e in record["edits"]][0] == "open" and record["edits"][-1]["op"] == "drag"
    assert record["source"]["mesh"]["sha256"] == originals["mesh.json"]
    mesh = jm.load_mesh(result_dir / "mesh_corrected.json")
    np.testing.assert_allclose(np.asarray(mesh.x), _x(studio), atol=1e-9)
    feas = json.loads((result_dir / "measures_corrected.json").read_text())["feasibility"]
    assert feas["k"] > 0 and np.isfinite(feas["d"])
    # a second save asks first; the original is never a target
    page.keyboard.press("e")
    page.wait_for_selector("#dialog:not([hidden])")
    page.keyboard.press("Escape")
    assert page.locator("#dialog").is_hidden()
    assert {p.name: _sha(p) for p in result_dir.iterdir() if p.name in originals} == originals
    # reopening the folder opens the correction
    from jaxmesh.studio.sources import open_result

    doc = open_result(result_dir)
    np.testing.assert_allclose(np.asarray(doc.mesh.x), np.asarray(mesh.x), atol=1e-9)
    assert doc.opened["mesh"] == "mesh_corrected.json"
    assert not page.problems, page.problems
    page.close()


# ------------------------------------------------------------------------------------------- a cohort folder
def _cohort(root, result_dir, files):
    rows = [("s_ok", "ok", "", "0.91"), ("s_flagged", "ok", "edge;thin", "0.30"), ("s_low", "ok", "", "0.40"),
            ("s_failed", "error", "", ""), ("s_broken", "ok", "", "0.95"), ("s_n20", "ok", "edge", "0.35")]
    for name, status, _, _ in rows:
        if status == "ok":
            shutil.copytree(result_dir, root / name, ignore=shutil.ignore_patterns("*_corrected*"))
    (root / "s_broken" / "mesh.json").write_text("{not json")
    ref = data.load_mni_slice(0)[1]
    jm.save_mesh(root / "s_n20" / "mesh.json", jm.mesh_from_mask(ref, n_medial=20),
                 meta=dict(image_path=str((files / "mni0.png").resolve())))
    lines = ["subject,input,status,error,fit_status,qc_flags,confidence,corrected,seconds"]
    for name, status, flags, conf in rows:
        err = "cannot read input.nii.gz: not a NIfTI file" if status == "error" else ""
        lines.append(f"{name},/data/{name}.nii.gz,{status},{err},CONVERGED,{flags},{conf},false,1.0")
    (root / "measures.csv").write_text("\n".join(lines) + "\n")
    return root


def test_order_subjects_worst_first(tmp_path):
    from jaxmesh.studio.sources import order_subjects, read_cohort

    root = tmp_path / "cohort"
    for name in ("a", "b", "c", "d"):
        (root / name).mkdir(parents=True)
        (root / name / "mesh.json").write_text("{}")
    (root / "measures.csv").write_text("subject,input,status,error,fit_status,qc_flags,confidence\n"
                                       "a,a.nii,ok,,CONVERGED,,0.9\nb,b.nii,ok,,CONVERGED,edge|thin,0.8\n"
                                       "c,c.nii,error,bad file,,,\nd,d.nii,ok,,CONVERGED,none,0.2\n")
    subs = order_subjects(read_cohort(root))
    assert [s.subject for s in subs] == ["d", "b", "a", "c"]  # lowest confidence first; the unopenable last
    assert subs[1].flags == ("edge", "thin") and not subs[-1].openable and subs[-1].error == "bad file"
    (root / "measures.csv").write_text("subject,input\na,a.nii\n")
    with pytest.raises(ValueError, match="subject and status"):
        read_cohort(root)


def test_cohort_steps_through_subjects_worst_first(browser, files, result_dir, tmp_path):
    root = _cohort(tmp_path / "cohort", result_dir, files)
    studio, running = _studio([str(root), "--model", str(files / "model_x1-6.npz")])
    try:
        page = _page(browser, running.url)
        order = page.evaluate("Array.from(document.querySelectorAll('#subject-select option')).map(o => o.value)")
        assert order == ["s_flagged", "s_n20", "s_low", "s_ok", "s_broken", "s_failed"]
        assert studio.session.doc.subject == "s_flagged"
        page.keyboard.press("n")  # next: s_n20, whose 20-node mesh does not match the 30-node model
        page.wait_for_function("window.studio.state.doc.subject === 's_n20'", timeout=LONG)
        assert "does not match the shape model" in page.inner_text("#modes-off")
        assert page.locator("#nodes circle").count() == 60
        page.keyboard.press("n")
        page.wait_for_function("window.studio.state.doc.subject === 's_low'", timeout=LONG)
        page.select_option("#subject-select", "s_broken")  # status ok, but its mesh.json is not JSON
        page.wait_for_function("window.studio.errors.length > 0")
        assert "not valid JSON" in page.inner_text("#banner-text")
        assert studio.session.doc.subject == "s_low"
        assert page.locator("#subject-select option[value=s_failed]").is_disabled()
        assert not page.problems, page.problems
        page.close()
    finally:
        running.stop()


# ------------------------------------------------------------------------------------------- the command line
def test_cli_errors_are_one_line_with_exit_2(files, result_dir, tmp_path, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    bad_png = tmp_path / "bad.png"
    bad_png.write_bytes(b"not a png")
    bad_dir = tmp_path / "bad_result"
    bad_dir.mkdir()
    (bad_dir / "mesh.json").write_text("{not json")
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        ([str(files / "mni0.png"), "--port", str(port)], f"port {port} on 127.0.0.1 is in use"),
        ([str(bad_png)], "cannot read image file"),
        ([str(bad_dir)], "is not valid JSON"),
        ([str(empty)], "neither a result folder"),
        ([str(tmp_path / "missing")], "does not exist"),
        ([str(result_dir), "--model", str(files / "model_n20.npz")], "does not match the shape model"),
        ([str(result_dir), "--host", "no-such-host.invalid"], "--host"),
    ]
    try:
        for argv, match in cases:
            code = main(["studio", *argv, "--no-browser"] + ([] if "--port" in argv else ["--port", "0"]))
            err = capsys.readouterr().err.strip()
            assert code == 2, (argv, err)
            assert len(err.splitlines()) == 1 and match in err, (argv, err)
    finally:
        busy.close()


def test_cli_serves_the_page(result_dir):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-m", "jaxmesh", "studio", str(result_dir), "--port", "0",
                             "--no-browser"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = ""
        for line in proc.stdout:
            if "serving" in line:
                break
        assert "serving http://127.0.0.1:" in line, (line, proc.poll())
        url = line.split("serving ")[1].split()[0]
        page = urllib.request.urlopen(url).read().decode()
        assert "<title>jaxmesh studio</title>" in page
        base, _, token = url.partition("?token=")
        assert len(token) >= 24, url
        state = json.loads(urllib.request.urlopen(f"{base}api/state?token={token}").read())
        assert state["doc"]["kind"] == "result" and len(state["x"]) == 90
        png = urllib.request.urlopen(f"{base}api/image.png?token={token}").read()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        proc.terminate()
        proc.wait(30)


def test_nifti_export_keeps_the_input_grid(files, tmp_path):
    """cc_mask.nii.gz: the mask on the input's voxels, the affine moved to the slice."""
    import nibabel

    from jaxmesh.studio.export import export
    from jaxmesh.studio.session import Session
    from jaxmesh.studio.sources import open_result

    img, ref, _ = data.load_mni_slice(0)
    vol = np.zeros((3, 233, 189), np.float32)
    vol[1] = np.rot90(img, -1)  # read_image(axis=0, rot90=1) shows vol[1] as the slice
    affine = np.array([[-1.0, 0, 0, 90], [0, 1.0, 0, -126], [0, 0, 1.0, -72], [0, 0, 0, 1]])
    nibabel.save(nibabel.Nifti1Image(vol, affine), tmp_path / "t1.nii.gz")
    res = tmp_path / "res"
    jm.save_mesh(res / "mesh.json", jm.mesh_from_mask(ref),
                 meta=dict(image_path=str(tmp_path / "t1.nii.gz"), slice=1, axis=0, rot90=1))
    doc = open_result(res)
    assert doc.pixel_mm == 1.0
    out = export(Session(doc))
    m = nibabel.load(res / "cc_mask_corrected.nii.gz")
    assert m.shape == (1, 233, 189)
    np.testing.assert_allclose(m.affine, affine @ np.array([[1, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    back = read_image(res / "cc_mask_corrected.nii.gz", slice_index=0, axis=0, rot90=1) > 0
    np.testing.assert_array_equal(back, read_image(res / "mask_corrected.png") > 0)
    assert len(out["files"]) == 6


def test_the_studio_fits_with_the_documents_pixel_size(tmp_path, monkeypatch):
    """The units contract reaches the studio: opening an image and "fit from here" both pass the document's
    pixel size to jm.segment, so the fit's lengths are in mm there too."""
    import cv2

    import jaxmesh as jm
    from jaxmesh.studio.session import Session
    from jaxmesh.studio.sources import open_image

    img, ref, _ = data.load_mni_slice(0, resolution=2)
    path = tmp_path / "slice2mm.png"
    cv2.imwrite(str(path), np.clip(img / img.max() * 255, 0, 255).astype(np.uint8))
    seen = []
    real = jm.segment

    def spy(*args, **kw):
        seen.append(kw.get("pixel_mm"))
        return real(*args, **kw)

    monkeypatch.setattr(jm, "segment", spy)
    doc = open_image(path, pixel_mm=2.0, progress=lambda text: None)
    assert doc.pixel_mm == 2.0 and seen == [2.0]
    session = Session(doc)
    session.fit()
    assert seen == [2.0, 2.0]
