// The slice and the mesh, drawn in SVG in image coordinates (x = col, y = row). Drawing only: the physics
// runs on the server (jm.simulate); this file turns pointer events into image points and back.
const NS = "http://www.w3.org/2000/svg";

function el(name, attrs, parent) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function pathOf(points, closed) {
  if (!points || !points.length) return "";
  let d = `M${points[0][1]},${points[0][0]}`;
  for (let i = 1; i < points.length; i++) d += `L${points[i][1]},${points[i][0]}`;
  return closed ? d + "Z" : d;
}

export class View {
  constructor(svg, handlers) {
    this.svg = svg;
    this.h = handlers;  // {grab(node, point), move(point), release()}
    this.img = svg.querySelector("#slice");
    this.springG = svg.querySelector("#springs");
    this.nodeG = svg.querySelector("#nodes");
    this.contour = svg.querySelector("#contour");
    this.original = svg.querySelector("#original");
    this.refG = svg.querySelector("#reference");
    this.region = svg.querySelector("#region");
    this.mouse = svg.querySelector("#mouse-spring");
    this.box = [0, 0, 100, 100];
    this.x = [];
    this.grabbed = -1;
    this.panning = null;
    svg.addEventListener("wheel", (e) => this.onWheel(e), { passive: false });
    svg.addEventListener("pointerdown", (e) => this.onDown(e));
    svg.addEventListener("pointermove", (e) => this.onMove(e));
    svg.addEventListener("pointerup", (e) => this.onUp(e));
    svg.addEventListener("pointercancel", (e) => this.onUp(e));
    new ResizeObserver(() => this.applyBox()).observe(svg);
  }

  setDocument(doc, topo) {
    this.doc = doc;
    this.topo = topo;
    const [h, w] = doc.shape;
    this.img.setAttribute("href", doc.image_url);
    for (const [k, v] of Object.entries({ x: -0.5, y: -0.5, width: w, height: h })) this.img.setAttribute(k, v);
    // one path per spring kind (stretch drawn last, on top), and one for the highlighted springs
    this.springG.replaceChildren();
    this.kindPaths = [];
    for (const k of [5, 4, 1, 2, 3, 0]) {
      const idx = [];
      topo.kind.forEach((kk, i) => { if (kk === k) idx.push(i); });
      if (!idx.length) continue;
      const path = el("path", { stroke: topo.colors[String(k)] || "#888", "data-kind": k, "data-count": idx.length },
        this.springG);
      this.kindPaths.push({ path, idx });
    }
    this.hlPath = el("path", { class: "hl", "data-count": 0 }, this.springG);
    this.hl = [];
    this.nodeG.replaceChildren();
    const medial = new Set(topo.medial);
    const n = topo.medial.length + topo.left.length + topo.right.length;
    this.circles = [];
    for (let i = 0; i < n; i++) {
      const c = el("circle", { class: medial.has(i) ? "medial" : "boundary", "data-node": i, r: 1 }, this.nodeG);
      this.circles.push(c);
    }
    this.refG.replaceChildren();
    for (const line of doc.reference || []) el("path", { d: pathOf(line, true) }, this.refG);
    this.original.setAttribute("d", doc.original ? pathOf(doc.original, true) : "");
    this.setRegion(null);
  }

  setPositions(x) {
    this.x = x;
    const t = this.topo;
    if (!t) return;
    const segs = (idx) => {
      let d = "";
      for (const k of idx) { const [i, j] = t.springs[k]; d += `M${x[i][1]},${x[i][0]}L${x[j][1]},${x[j][0]}`; }
      return d;
    };
    for (const { path, idx } of this.kindPaths) path.setAttribute("d", segs(idx));
    this.hlPath.setAttribute("d", segs(this.hl));
    this.circles.forEach((c, i) => { c.setAttribute("cx", x[i][1]); c.setAttribute("cy", x[i][0]); });
    this.contour.setAttribute("d", pathOf(t.polygon.map((i) => x[i]), true));
    if (this.grabbed >= 0 && this.point) this.drawMouse();
  }

  setRegion(region) {
    if (!region) { this.region.setAttribute("r", 0); this.region.setAttribute("visibility", "hidden"); return; }
    this.region.setAttribute("cx", region.center[1]);
    this.region.setAttribute("cy", region.center[0]);
    this.region.setAttribute("r", region.radius);
    this.region.setAttribute("visibility", "visible");
  }

  highlight(indices) {
    this.hl = indices || [];
    const kind = this.hl.length ? this.topo.kind[this.hl[0]] : 0;
    this.hlPath.setAttribute("stroke", this.topo.colors[String(kind)] || "#888");
    this.hlPath.setAttribute("data-count", this.hl.length);
    if (this.x.length) this.setPositions(this.x);
  }

  fitView() {
    const x = this.x;
    if (!x.length) return;
    let r0 = Infinity, r1 = -Infinity, c0 = Infinity, c1 = -Infinity;
    for (const [r, c] of x) { r0 = Math.min(r0, r); r1 = Math.max(r1, r); c0 = Math.min(c0, c); c1 = Math.max(c1, c); }
    const pad = Math.max(12, 0.45 * Math.max(r1 - r0, c1 - c0));
    this.box = [c0 - pad, r0 - pad, c1 - c0 + 2 * pad, r1 - r0 + 2 * pad];
    this.applyBox();
  }

  applyBox() {
    const [x, y, w, h] = this.box;
    this.svg.setAttribute("viewBox", `${x} ${y} ${w} ${h}`);
    const rect = this.svg.getBoundingClientRect();
    const scale = Math.min(rect.width / w, rect.height / h) || 1;
    const r = 4.2 / scale;
    for (const c of this.circles || []) c.setAttribute("r", c.classList.contains("medial") ? r * 1.05 : r);
  }

  toImage(evt) {
    const p = this.svg.createSVGPoint();
    p.x = evt.clientX; p.y = evt.clientY;
    const q = p.matrixTransform(this.svg.getScreenCTM().inverse());
    return [q.y, q.x];  // (row, col)
  }

  toScreen(point) {
    const p = this.svg.createSVGPoint();
    p.x = point[1]; p.y = point[0];
    const q = p.matrixTransform(this.svg.getScreenCTM());
    return [q.x, q.y];
  }

  drawMouse() {
    const a = this.x[this.grabbed];
    this.mouse.setAttribute("x1", a[1]); this.mouse.setAttribute("y1", a[0]);
    this.mouse.setAttribute("x2", this.point[1]); this.mouse.setAttribute("y2", this.point[0]);
    this.mouse.setAttribute("visibility", "visible");
  }

  onDown(e) {
    const node = e.target.getAttribute && e.target.getAttribute("data-node");
    if (node !== null && node !== undefined && e.button === 0 && !e.shiftKey) {
      this.grabbed = Number(node);
      this.point = this.toImage(e);
      this.svg.setPointerCapture(e.pointerId);
      this.circles[this.grabbed].classList.add("grabbed");
      this.drawMouse();
      this.h.grab(this.grabbed, this.point);
      e.preventDefault();
    } else if (e.button === 1 || e.button === 2 || e.shiftKey || e.button === 0) {
      this.panning = { start: this.toImage(e), box: this.box.slice() };
      this.svg.setPointerCapture(e.pointerId);
    }
  }

  onMove(e) {
    if (this.grabbed >= 0) {
      this.point = this.toImage(e);
      this.drawMouse();
      this.h.move(this.point);
    } else if (this.panning) {
      const p = this.toImage(e);
      const [r0, c0] = this.panning.start;
      this.box[0] -= p[1] - c0; this.box[1] -= p[0] - r0;
      this.applyBox();
    }
  }

  onUp(e) {
    if (this.grabbed >= 0) {
      this.circles[this.grabbed].classList.remove("grabbed");
      this.grabbed = -1;
      this.mouse.setAttribute("visibility", "hidden");
      this.h.release();
    }
    this.panning = null;
  }

  onWheel(e) {
    e.preventDefault();
    this.zoom(Math.exp(e.deltaY * 0.0015), this.toImage(e));
  }

  zoom(f, at) {
    const [x, y, w, h] = this.box;
    const [r, c] = at || [y + h / 2, x + w / 2];
    this.box = [c - (c - x) * f, r - (r - y) * f, w * f, h * f];
    this.applyBox();
  }
}

// Springs of one deformation type, in the order of paper eq. 13 (stretch 0 = medial 0-1, ...).
export function springsOfKind(topo, kind) {
  const out = [];
  topo.kind.forEach((k, i) => { if (k === kind) out.push(i); });
  return out;
}
