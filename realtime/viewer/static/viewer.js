// syncviolin view: the streamed violinist drawn live with a canvas-2D perspective renderer.
//
// Data: /skeleton.json (joint names, parents, label classes) once, then /events (Server-Sent Events),
// each event {seq, frame: {index, time_s, joints[75][3], codes[4], confidence[4], onset, pitch_hz,
// pitch_confidence, latency_ms}, status: {fps, p50_ms, p99_ms, dropped, uptime_s, input, bad_blocks,
// osc_errors, failing, destinations} (only the first four are drawn), bad_datagrams (syncviolin
// view's rejected OSC datagrams; null in the engine's view)}. Joints are metres in the native frame:
// z up, x to the performer's right, y forward (towards the audience), origin on the floor between the
// feet. pitch_hz is the heard f0 (0: unvoiced; null or absent: none heard).
// The violin and the bow come with each frame: frame.violin and frame.bow, {position, quaternion (x, y, z, w),
// points}, estimated by the server from the joints (models.instrument.props, the one estimate the OSC
// streams and the preview use too; the page estimates nothing). Violin axes: +x across the strings
// towards the E string, +y from the endpin towards the scroll, +z out of the top; bow: +y frog → tip,
// +z from the hair towards the stick.
"use strict";

(() => {
  // ------------------------------------------------------------------ look
  const COLORS = {
    bone: "#3cc8ff",          // the skeleton (used nowhere else on the page)
    joint: "#e6f6ff",
    stale: "#4b5563",         // the last pose, shown grey while waiting for the stream
    staleJoint: "#6b7280",
    shadow: "rgba(0, 0, 0, 0.45)",
    grid: "rgba(120, 140, 175, 0.16)",
    gridAxis: "rgba(150, 170, 205, 0.30)",
    spot: "rgba(120, 150, 210, 0.10)",
    body: "rgba(176, 82, 34, 0.82)", bodyEdge: "#e08a4c",
    neck: "#5a2a12", board: "#15100c",
    string: "rgba(225, 225, 215, 0.75)", active: "#ffe066",
    stick: "#b07a42", hair: "rgba(240, 236, 224, 0.85)",
  };
  const STALE_MS = 1000;              // "waiting for stream" after this long without a new frame
  const FLASH_MS = 150;               // the notes readout lights this long when a note begins
  const FOV = 36 * Math.PI / 180;      // vertical field of view
  const NEAR = 0.05;                   // m, near plane
  // Default orbit: in front of the performer, a little to their right, from above. The page's address
  // may say otherwise: ?az=20&el=25&dist=3.3 (degrees from straight in front towards the performer's
  // right; degrees above the horizon; metres from the target).
  const HOME = { az: 20 * Math.PI / 180, el: 25 * Math.PI / 180, dist: 3.3 };
  {
    const q = new URLSearchParams(window.location.search);
    for (const [k, scale] of [["az", Math.PI / 180], ["el", Math.PI / 180], ["dist", 1]]) {
      const x = parseFloat(q.get(k));
      if (Number.isFinite(x)) HOME[k] = x * scale;
    }
  }

  // Violin and bow geometry, metres (full-size violin, DESIGN.md §8).
  const VIOLIN_LENGTH = 0.59, BODY_LENGTH = 0.356, BRIDGE_S = 0.161, NUT_S = 0.489;
  const FINGERBOARD_END_S = NUT_S - 0.27;
  const BODY_OUTLINE = [[0.0, 0.0], [0.015, 0.068], [0.065, 0.101], [0.125, 0.094], [0.152, 0.070],
    [0.185, 0.055], [0.218, 0.072], [0.280, 0.083], [0.328, 0.064], [0.356, 0.0]];  // (along, half width)

  // ------------------------------------------------------------------ state
  const canvas = document.getElementById("stage");
  const ctx = canvas.getContext("2d");
  const $ = (id) => document.getElementById(id);
  let skel = null;                      // /skeleton.json
  let J = {};                           // joint name → index
  let state = null;                     // newest event
  let lastSeq = 0, lastFrameAt = -Infinity;
  let lastNotes = -1, noteAt = -Infinity;  // the server's count of onsets; when it last grew
  const cam = { ...HOME, tx: 0, ty: 0.05, tz: 0.86 };
  // for scripts and checks: events and new frames received, waiting, a live pose drawn, the camera
  // and pitchText, the pitch readout's wording
  const view = { frames: 0, events: 0, waiting: true, drawn: false, camera: null, pitchText: null };
  window.syncviolinView = view;

  // ------------------------------------------------------------------ vectors
  const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const len = (a) => Math.hypot(a[0], a[1], a[2]);
  const norm = (a) => { const l = len(a); return l > 1e-9 ? mul(a, 1 / l) : [0, 0, 0]; };
  const mid = (a, b) => mul(add(a, b), 0.5);
  const UP = [0, 0, 1];

  // ------------------------------------------------------------------ camera
  let basis = null;
  function setupCamera(w, h) {
    const ce = Math.cos(cam.el);
    const dir = [Math.sin(cam.az) * ce, Math.cos(cam.az) * ce, Math.sin(cam.el)];  // target → eye
    const eye = add([cam.tx, cam.ty, cam.tz], mul(dir, cam.dist));
    const f = mul(dir, -1);
    const r = norm(cross(f, UP));
    const u = cross(r, f);
    basis = { eye, f, r, u, w, h, focal: (h / 2) / Math.tan(FOV / 2) };
  }
  function toCam(p) {
    const d = sub(p, basis.eye);
    return [dot(d, basis.r), dot(d, basis.u), dot(d, basis.f)];
  }
  function toScreen(c) {
    const s = basis.focal / c[2];
    return [basis.w / 2 + c[0] * s, basis.h / 2 - c[1] * s, c[2]];
  }
  function project(p) {
    const c = toCam(p);
    return c[2] > NEAR ? toScreen(c) : null;
  }
  // A segment in screen space, clipped at the near plane; null when wholly behind the eye.
  function projectSegment(a, b) {
    let ca = toCam(a), cb = toCam(b);
    if (ca[2] <= NEAR && cb[2] <= NEAR) return null;
    if (ca[2] <= NEAR || cb[2] <= NEAR) {
      const t = (NEAR - ca[2]) / (cb[2] - ca[2]);
      const cc = [ca[0] + t * (cb[0] - ca[0]), ca[1] + t * (cb[1] - ca[1]), NEAR];
      if (ca[2] <= NEAR) ca = cc; else cb = cc;
    }
    return [toScreen(ca), toScreen(cb)];
  }
  const pixels = (metres, depth) => Math.max(0.6, metres * basis.focal / depth);

  // ------------------------------------------------------------------ the scene
  function drawFloor() {
    const R = 2.0, step = 0.25;
    ctx.lineWidth = 1;
    for (let v = -R; v <= R + 1e-9; v += step) {
      const axis = Math.abs(v) < 1e-9;
      ctx.strokeStyle = axis ? COLORS.gridAxis : COLORS.grid;
      for (const [a, b] of [[[v, -R, 0], [v, R, 0]], [[-R, v, 0], [R, v, 0]]]) {
        const s = projectSegment(a, b);
        if (!s) continue;
        ctx.beginPath(); ctx.moveTo(s[0][0], s[0][1]); ctx.lineTo(s[1][0], s[1][1]); ctx.stroke();
      }
    }
    // a soft spot of light under the performer
    const pts = [];
    for (let i = 0; i < 48; i++) {
      const t = (i / 48) * 2 * Math.PI;
      const p = project([cam.tx + 0.7 * Math.cos(t), cam.ty + 0.7 * Math.sin(t), 0]);
      if (p) pts.push(p);
    }
    if (pts.length > 2) {
      ctx.fillStyle = COLORS.spot;
      ctx.beginPath(); pts.forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
      ctx.closePath(); ctx.fill();
    }
  }

  function isFinger(j) { return (j >= 13 && j <= 35) || (j >= 40 && j <= 62); }
  function isTip(j) { return skel.names[j].endsWith("_tip"); }

  function validJoints(joints) {
    if (!Array.isArray(joints) || joints.length !== skel.names.length) return null;
    for (const p of joints) {
      if (!Array.isArray(p) || p.length !== 3 || !p.every(Number.isFinite)) return null;
    }
    return joints;
  }

  // The props of a frame as the drawing wants them: the violin's endpin (chin) and axes b, a, n (the
  // columns of its rotation), the bow's frog, tip, direction and its +z (the stick's side); null when the
  // frame has none (or they are not finite numbers).
  function axes(q) {
    const [x, y, z, w] = q;
    return [[1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)],
      [2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w)],
      [2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)]];
  }
  const finite = (a, n) => Array.isArray(a) && a.length === n && a.every(Number.isFinite);
  function instrumentOf(frame) {
    const v = frame && frame.violin, w = frame && frame.bow;
    if (!v || !w || !finite(v.position, 3) || !finite(v.quaternion, 4) || !finite(w.quaternion, 4) ||
      !Array.isArray(w.points) || w.points.length !== 2 || !w.points.every((p) => finite(p, 3))) return null;
    const [b, a, n] = axes(v.quaternion), bz = axes(w.quaternion)[2];
    const [frog, tip] = w.points;
    return { chin: v.position, a, b, n, frog, tip, bowDir: norm(sub(tip, frog)), bowUp: bz };
  }
  const onViolin = (v, s, w, h) => add(add(add(v.chin, mul(v.a, s)), mul(v.b, w)), mul(v.n, h));

  function line(p, q, width, color) {
    const s = projectSegment(p, q);
    if (!s) return;
    ctx.strokeStyle = color;
    ctx.lineWidth = pixels(width, Math.max(NEAR, (s[0][2] + s[1][2]) / 2));
    ctx.beginPath(); ctx.moveTo(s[0][0], s[0][1]); ctx.lineTo(s[1][0], s[1][1]); ctx.stroke();
  }

  function drawViolin(v, stringCode, stale) {
    const outline = [];
    for (const [s, w] of BODY_OUTLINE) outline.push(onViolin(v, s, w, 0));
    for (let i = BODY_OUTLINE.length - 2; i > 0; i--) {
      const [s, w] = BODY_OUTLINE[i];
      outline.push(onViolin(v, s, -w, 0));
    }
    const pts = outline.map(project);
    if (pts.every(Boolean)) {
      ctx.fillStyle = stale ? "rgba(90, 90, 95, 0.55)" : COLORS.body;
      ctx.strokeStyle = stale ? COLORS.staleJoint : COLORS.bodyEdge;
      ctx.lineWidth = 1.2;
      ctx.beginPath(); pts.forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
      ctx.closePath(); ctx.fill(); ctx.stroke();
    }
    const neck = stale ? COLORS.stale : COLORS.neck;
    line(onViolin(v, BODY_LENGTH, 0, 0.005), onViolin(v, VIOLIN_LENGTH - 0.02, 0, 0.01), 0.026, neck);
    const scroll = project(onViolin(v, VIOLIN_LENGTH - 0.015, 0, 0.012));
    if (scroll) {
      ctx.fillStyle = neck;
      ctx.beginPath(); ctx.arc(scroll[0], scroll[1], pixels(0.02, scroll[2]), 0, 2 * Math.PI); ctx.fill();
    }
    line(onViolin(v, FINGERBOARD_END_S, 0, 0.02), onViolin(v, NUT_S, 0, 0.02), 0.034, COLORS.board);
    line(onViolin(v, BRIDGE_S, -0.021, 0.028), onViolin(v, BRIDGE_S, 0.021, 0.028), 0.006, "#d9c7a0");
    for (let k = 0; k < 4; k++) {  // code 0 = E (on the +b side) … 3 = G
      const o = 1.5 - k;
      const active = !stale && k === stringCode;
      line(onViolin(v, BRIDGE_S, o * 0.011, 0.033), onViolin(v, NUT_S, o * 0.0055, 0.024),
        active ? 0.0035 : 0.0012, active ? COLORS.active : COLORS.string);
    }
  }

  function drawBow(v, stale) {
    // the stick 19 mm above the hair; the hair is the line nearer the strings
    const lift = mul(v.bowUp, 0.019);
    line(v.frog, add(v.frog, mul(v.bowDir, 0.65)), 0.004, stale ? COLORS.stale : COLORS.hair);
    line(add(v.frog, lift), add(v.tip, mul(lift, 0.5)), 0.008, stale ? COLORS.stale : COLORS.stick);
    line(add(v.frog, mul(lift, 0.5)), add(add(v.frog, lift), mul(v.bowDir, -0.06)), 0.018,
      stale ? COLORS.stale : "#2b1a10");  // the frog and the screw behind the hand
  }

  function drawScene(P, frame, stale) {
    const codes = frame.codes;
    // shadow on the floor
    ctx.lineCap = "round";
    for (let j = 0; j < P.length; j++) {
      const p = skel.parents[j];
      if (p < 0) continue;
      line([P[p][0], P[p][1], 0.001], [P[j][0], P[j][1], 0.001], isFinger(j) ? 0.008 : 0.03, COLORS.shadow);
    }
    // everything else back to front
    const items = [];
    for (let j = 0; j < P.length; j++) {
      const p = skel.parents[j];
      if (p >= 0) {
        const depth = toCam(mid(P[p], P[j]))[2];
        const width = isFinger(j) ? 0.007 : 0.022, color = stale ? COLORS.stale : COLORS.bone;
        items.push([depth, () => line(P[p], P[j], width, color)]);
      }
      const depth = toCam(P[j])[2];
      items.push([depth - 0.001, () => {
        const s = project(P[j]);
        if (!s) return;
        ctx.fillStyle = stale ? COLORS.staleJoint : COLORS.joint;
        const r = isFinger(j) ? (isTip(j) ? 0.005 : 0.0045) : (j === J.head ? 0.03 : 0.016);
        ctx.beginPath(); ctx.arc(s[0], s[1], pixels(r, s[2]), 0, 2 * Math.PI); ctx.fill();
      }]);
    }
    const v = instrumentOf(frame);
    view.props = v ? { endpin: v.chin, frog: v.frog, tip: v.tip } : null;  // what was drawn (for checks)
    if (v) {
      items.push([toCam(onViolin(v, 0.2, 0, 0))[2], () => drawViolin(v, codes ? codes[1] : -1, stale)]);
      items.push([toCam(add(v.frog, mul(v.bowDir, 0.3)))[2], () => drawBow(v, stale)]);
    }
    items.sort((x, y) => y[0] - x[0]);
    for (const [, draw] of items) draw();
  }

  // ------------------------------------------------------------------ readouts
  function ordinal(n) {
    const suffix = n % 100 >= 11 && n % 100 <= 13 ? "th" : ({ 1: "st", 2: "nd", 3: "rd" }[n % 10] || "th");
    return n + suffix;
  }
  function className(head, code) {
    const names = skel && skel.classes[head];
    if (!names || !Number.isInteger(code) || code < 0 || code >= names.length) return "—";
    const name = names[code];
    if (head === "position" && name !== "none") return ordinal(Number(name));
    if (head === "bow" && name !== "none") return (name === "up" ? "\u2191 " : "\u2193 ") + name;
    return name;
  }
  const fmt = (x, d = 1) => (Number.isFinite(x) ? x.toFixed(d) : "—");
  // The heard pitch as the nearest equal-tempered note (A4 = 440 Hz), its offset in cents and the
  // tracker's confidence: "A4 +12 c (0.93)"; "—" when unvoiced (f0 0) or not sent.
  const NOTE_NAMES = ["C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B"];
  function pitchText(hz, conf) {
    if (!Number.isFinite(hz) || hz <= 0) return "—";
    const midi = 69 + 12 * Math.log2(hz / 440);
    const n = Math.round(midi);
    const cents = Math.round(100 * (midi - n)) || 0;  // no "-0"
    const name = NOTE_NAMES[((n % 12) + 12) % 12] + (Math.floor(n / 12) - 1);
    const text = `${name} ${cents < 0 ? "-" : "+"}${Math.abs(cents)} c`;
    return Number.isFinite(conf) ? `${text} (${conf.toFixed(2)})` : text;
  }
  view.pitchText = pitchText;
  function mediaTime(t) {
    if (!Number.isFinite(t)) return "—";
    const m = Math.floor(t / 60), s = t - 60 * m;
    return `${m}:${s < 10 ? "0" : ""}${s.toFixed(3)}`;
  }
  const shown = {};
  function setText(id, text) {
    if (shown[id] !== text) { shown[id] = text; $(id).textContent = text; }
  }
  function setClass(id, cls) {
    if (shown["class:" + id] !== cls) { shown["class:" + id] = cls; $(id).className = cls; }
  }
  function updateReadouts(waiting) {
    const f = state && state.frame, st = state && state.status;
    setClass("conn", "conn " + (waiting ? "waiting" : "live"));
    setText("conn", waiting ? "waiting" : "live");
    setClass("waiting", waiting ? "show" : "");
    setClass("hud", waiting && state && state.frame ? "stale" : "");
    if (!skel) return;
    skel.heads.forEach((h, i) => {
      const code = f && Array.isArray(f.codes) ? f.codes[i] : null;
      const conf = f && Array.isArray(f.confidence) ? f.confidence[i] : null;
      const name = className(h, code);
      setText("v-" + h, name);
      setClass("h-" + h, "head" + (name === "none" || name === "—" ? " none" : ""));
      const width = `${Math.round(100 * Math.max(0, Math.min(1, Number(conf) || 0)))}%`;
      if (shown["w:" + h] !== width) { shown["w:" + h] = width; $("c-" + h).style.width = width; }
    });
    setText("s-frame", f && Number.isFinite(f.index) ? String(f.index) : "—");
    setText("s-time", f ? mediaTime(f.time_s) : "—");
    setText("s-pitch", f ? pitchText(f.pitch_hz, f.pitch_confidence) : "—");
    if (st && (Number.isFinite(st.p50_ms) || Number.isFinite(st.p99_ms))) {
      setText("s-latency", `${fmt(st.p50_ms, 1)} / ${fmt(st.p99_ms, 1)} ms`);
    } else if (f && Number.isFinite(f.latency_ms)) {
      setText("s-latency", `${fmt(f.latency_ms, 1)} ms`);
    } else {
      setText("s-latency", "—");
    }
    setText("s-fps", st ? fmt(st.fps, 1) : "—");
    setText("s-dropped", st && Number.isFinite(st.dropped) ? String(st.dropped) : "—");
    // OSC datagrams `syncviolin view` rejected (null in the engine's own view: the row stays hidden)
    const bad = state && Number.isFinite(state.bad_datagrams) ? String(state.bad_datagrams) : null;
    if (shown["bad-hidden"] !== (bad === null)) {
      shown["bad-hidden"] = bad === null;
      $("t-bad").hidden = $("s-bad").hidden = bad === null;
    }
    setText("s-bad", bad === null ? "—" : bad);
    const notes = state && Number.isFinite(state.notes) ? state.notes : null;
    setText("s-notes-n", notes === null ? "—" : String(notes));
    setClass("note-flash", "flash" + (performance.now() - noteAt < FLASH_MS ? " on" : ""));
  }

  // ------------------------------------------------------------------ loop
  // Drawn only when something changed (a new event, the camera, the size, the waiting state), so an
  // idle page or one fed at 30 events/s costs no more than that.
  let dirty = true, wasWaiting = null;
  const redraw = () => { dirty = true; };
  function render(now) {
    requestAnimationFrame(render);
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
      dirty = true;
    }
    const waiting = now - lastFrameAt > STALE_MS;
    if (waiting !== wasWaiting) { wasWaiting = waiting; dirty = true; }
    if (!dirty) return;
    dirty = false;
    view.waiting = waiting;
    const P = skel && state && state.frame ? validJoints(state.frame.joints) : null;
    if (P && !waiting) {  // follow the performer across the floor, gently
      const pel = P[J.pelvis];
      const dx = pel[0] - cam.tx, dy = pel[1] - cam.ty;
      cam.tx += 0.08 * dx; cam.ty += 0.08 * dy;
      if (Math.hypot(dx, dy) > 0.002) dirty = true;  // still gliding: draw the next frame too
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    setupCamera(w, h);
    view.camera = { az: cam.az, el: cam.el, dist: cam.dist, tx: cam.tx, ty: cam.ty, tz: cam.tz, fov: FOV };
    drawFloor();
    view.drawn = false;
    if (P) {
      drawScene(P, state.frame, waiting);
      view.drawn = !waiting;
    }
    updateReadouts(waiting);
  }

  function connect() {
    const es = new EventSource("/events");
    es.onmessage = (e) => {
      let msg;
      try { msg = JSON.parse(e.data); } catch (err) { return; }
      view.events++;
      state = msg;
      dirty = true;
      if (Number.isFinite(msg.notes) && msg.notes > lastNotes) {  // a note began since the last event
        if (lastNotes >= 0) { noteAt = performance.now(); setTimeout(redraw, FLASH_MS + 20); }
        lastNotes = msg.notes;
      }
      if (msg.seq && msg.seq !== lastSeq) {
        lastSeq = msg.seq;
        lastFrameAt = performance.now();
        view.frames++;
      }
    };
    // EventSource reconnects by itself (the server asks for 1 s); the page shows "waiting" meanwhile
  }

  // ------------------------------------------------------------------ orbit, zoom, reset
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, az: cam.az, el: cam.el };
    canvas.setPointerCapture(e.pointerId);
    canvas.classList.add("dragging");
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    cam.az = drag.az - (e.clientX - drag.x) * 0.008;
    cam.el = Math.max(-0.25, Math.min(1.45, drag.el + (e.clientY - drag.y) * 0.006));
    redraw();
  });
  const endDrag = () => { drag = null; canvas.classList.remove("dragging"); };
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    cam.dist = Math.max(0.8, Math.min(12, cam.dist * Math.exp(e.deltaY * 0.001)));
    redraw();
  }, { passive: false });
  canvas.addEventListener("dblclick", () => { Object.assign(cam, HOME); redraw(); });

  fetch("/skeleton.json").then((r) => r.json()).then((s) => {
    skel = s;
    J = Object.fromEntries(s.names.map((n, i) => [n, i]));
    if (s.hint) $("hint").textContent = s.hint;
    redraw();
    connect();
  }).catch((err) => {
    $("hint").textContent = `cannot load /skeleton.json: ${err}`;
  });
  requestAnimationFrame(render);
})();
