// povl viewer: draws a recording's road, its vehicles frame by frame, forecasts and planning scenarios
// on one canvas. Plain canvas 2D, no library: the page must open from file:// with no network.
// The data is the JSON in <script id="povl-data">; arrays are base64 typed arrays ({dtype, shape, b64}).
"use strict";

(function () {
  const COLOURS = {
    background: "#e8eae3",
    roles: {"main": "#6e7073", "slip road": "#8a7f99", "auxiliary lane": "#6f8a6f", "off-ramp": "#99857a",
            "not modelled": "#a3a3a3"},
    road: "#6e7073", marking: "#ffffff", path: "#f5d76e",
    classes: {car: "#1f77b4", truck: "#ff7f0e", van: "#2ca02c", bus: "#9467bd", motorcycle: "#8c564b"},
    other: "#17becf", selected: "#000000",
    forecasts: ["#ff00ff", "#00c0c0", "#ffd000", "#7fff00"],
    ev: "#d62728", plan: "#d62728", planForecast: "#ff9896",
  };
  const TYPES = {float32: Float32Array, int32: Int32Array, int16: Int16Array, uint16: Uint16Array, uint8: Uint8Array};

  function unpack(p) {
    const bytes = Uint8Array.from(atob(p.b64), (c) => c.charCodeAt(0));
    const out = new TYPES[p.dtype](bytes.buffer);
    out.shape = p.shape;
    return out;
  }

  const data = JSON.parse(document.getElementById("povl-data").textContent);
  const v = data.vehicles;
  const frames = unpack(v.frames), offsets = unpack(v.offsets), track = unpack(v.track);
  const vx = unpack(v.x), vy = unpack(v.y), vheading = unpack(v.heading), vspeed = unpack(v.speed);
  const vlane = unpack(v.lane), ids = unpack(v.ids), lengths = unpack(v.length), widths = unpack(v.width);
  const classIndex = unpack(v.class_index);
  const lanelets = data.road.lanelets.map((l) => ({id: l.id, role: l.role, left: unpack(l.left), right: unpack(l.right)}));
  const paths = data.road.paths.map((p) => unpack(p.xy));
  const forecasts = data.forecasts.map((f, i) => ({
    name: f.name, steps: f.steps, frame: unpack(f.frame), track: unpack(f.track), mean: unpack(f.mean),
    cov: unpack(f.cov), colour: COLOURS.forecasts[i % COLOURS.forecasts.length], on: true,
    probability: f.probability ? unpack(f.probability) : null,  // a mode's layer: each forecast's probability
  }));
  const plans = data.plans.map((p) => ({
    name: p.name, world: p.world, trackId: p.track_id, size: p.ev_size, frames: unpack(p.frames), ev: unpack(p.ev),
    heading: unpack(p.ev_heading), plan: unpack(p.plan), forecast: unpack(p.forecast), metrics: p.metrics,
    collision: p.collision, atFault: p.at_fault, forecastTrack: unpack(p.forecast_track),
  }));

  const canvas = document.getElementById("view");
  const ctx = canvas.getContext("2d");
  const info = document.getElementById("info");
  const slider = document.getElementById("seek");
  const label = document.getElementById("frame-label");
  const state = {index: 0, playing: false, speed: 1, cx: 0, cy: 0, scale: 2, selected: -1, follow: false,
                 sigma1: true, sigma2: true, plan: plans.length ? 0 : -1, last: 0, carry: 0};

  // -- the view transform: world (x right, y up) [m] to canvas pixels --------------------------------
  function toCanvas(x, y) {
    return [canvas.width / 2 + (x - state.cx) * state.scale, canvas.height / 2 - (y - state.cy) * state.scale];
  }
  function toWorld(px, py) {
    return [state.cx + (px - canvas.width / 2) / state.scale, state.cy - (py - canvas.height / 2) / state.scale];
  }
  function fit() {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    const grow = (arr) => { for (let i = 0; i < arr.length; i += 2) {
      x0 = Math.min(x0, arr[i]); x1 = Math.max(x1, arr[i]); y0 = Math.min(y0, arr[i + 1]); y1 = Math.max(y1, arr[i + 1]); } };
    lanelets.forEach((l) => { grow(l.left); grow(l.right); });
    data.road.markings.forEach((m) => { x0 = Math.min(x0, m.x0); x1 = Math.max(x1, m.x1);
      y0 = Math.min(y0, m.y); y1 = Math.max(y1, m.y); });
    if (!isFinite(x0)) { for (let i = 0; i < vx.length; i++) { x0 = Math.min(x0, vx[i]); x1 = Math.max(x1, vx[i]);
      y0 = Math.min(y0, vy[i]); y1 = Math.max(y1, vy[i]); } }
    if (!isFinite(x0)) { x0 = -50; x1 = 50; y0 = -50; y1 = 50; }
    state.cx = (x0 + x1) / 2; state.cy = (y0 + y1) / 2;
    state.scale = 0.95 * Math.min(canvas.width / Math.max(x1 - x0, 1), canvas.height / Math.max(y1 - y0, 1));
  }

  // -- drawing ---------------------------------------------------------------------------------------
  function polyline(arr, close) {
    ctx.beginPath();
    for (let i = 0; i < arr.length; i += 2) {
      const [px, py] = toCanvas(arr[i], arr[i + 1]);
      if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
    }
    if (close) ctx.closePath();
  }
  function drawRoad() {
    for (const l of lanelets) {
      ctx.beginPath();
      for (let i = 0; i < l.left.length; i += 2) {
        const [px, py] = toCanvas(l.left[i], l.left[i + 1]);
        if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      }
      for (let i = l.right.length - 2; i >= 0; i -= 2) ctx.lineTo(...toCanvas(l.right[i], l.right[i + 1]));
      ctx.closePath();
      ctx.fillStyle = COLOURS.roles[l.role] || COLOURS.roles["not modelled"];
      ctx.fill();
    }
    ctx.strokeStyle = COLOURS.marking; ctx.lineWidth = 1;
    for (const l of lanelets) { polyline(l.left); ctx.stroke(); polyline(l.right); ctx.stroke(); }
    const byDirection = {};
    data.road.markings.forEach((m) => { (byDirection[m.direction] = byDirection[m.direction] || []).push(m); });
    for (const list of Object.values(byDirection)) {  // highD: the carriageway between its outer markings
      const ys = list.map((m) => m.y);
      const [ax, ay] = toCanvas(list[0].x0, Math.max(...ys)), [bx, by] = toCanvas(list[0].x1, Math.min(...ys));
      ctx.fillStyle = COLOURS.road; ctx.fillRect(ax, ay, bx - ax, by - ay);
      for (const m of list) {
        ctx.setLineDash(m.edge ? [] : [12, 12]);
        ctx.beginPath(); ctx.moveTo(...toCanvas(m.x0, m.y)); ctx.lineTo(...toCanvas(m.x1, m.y)); ctx.stroke();
      }
      ctx.setLineDash([]);
    }
    ctx.strokeStyle = COLOURS.path; ctx.setLineDash([4, 6]);
    paths.forEach((p) => { polyline(p); ctx.stroke(); });
    ctx.setLineDash([]);
  }
  function box(x, y, heading, length, width, fill, outline) {
    const c = Math.cos(heading), s = Math.sin(heading);
    const corners = [[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]].map(([a, b]) =>
      toCanvas(x + a * length * c - b * width * s, y + a * length * s + b * width * c));
    ctx.beginPath(); corners.forEach(([px, py], i) => (i ? ctx.lineTo(px, py) : ctx.moveTo(px, py))); ctx.closePath();
    ctx.fillStyle = fill; ctx.fill();
    if (outline) { ctx.strokeStyle = outline; ctx.lineWidth = 2; ctx.stroke(); }
  }
  function ellipse(mx, my, cxx, cxy, cyy, k, colour, dashed) {
    const tr = cxx + cyy, det = cxx * cyy - cxy * cxy, disc = Math.sqrt(Math.max(tr * tr / 4 - det, 0));
    const l1 = tr / 2 + disc, l2 = Math.max(tr / 2 - disc, 0);
    const angle = Math.abs(cxy) > 1e-12 ? Math.atan2(l1 - cxx, cxy) : (cxx >= cyy ? 0 : Math.PI / 2);
    const [px, py] = toCanvas(mx, my);
    ctx.beginPath();
    ctx.ellipse(px, py, Math.max(k * Math.sqrt(l1) * state.scale, 1), Math.max(k * Math.sqrt(l2) * state.scale, 1),
                -angle, 0, 2 * Math.PI);
    ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.setLineDash(dashed ? [5, 4] : []); ctx.stroke();
    ctx.setLineDash([]);
  }
  function latestAtOrBefore(sorted, value) {  // index of the last entry <= value (-1: none)
    let lo = 0, hi = sorted.length - 1, found = -1;
    while (lo <= hi) { const mid = (lo + hi) >> 1; if (sorted[mid] <= value) { found = mid; lo = mid + 1; } else hi = mid - 1; }
    return found;
  }
  function drawForecasts(frame, replacedIndex) {
    for (const f of forecasts) {
      if (!f.on || !f.frame.length) continue;
      const last = latestAtOrBefore(f.frame, frame);  // the latest forecast, shown until the next one
      if (last < 0 || frame - f.frame[last] >= data.meta.forecast_hold) continue;
      const made = f.frame[last], h = f.steps.length;
      for (let i = last; i >= 0 && f.frame[i] === made; i--) {
        if (f.track[i] === replacedIndex) continue;  // the recorded vehicle the EV has replaced
        const base = i * h;
        ctx.globalAlpha = f.probability ? 0.15 + 0.85 * f.probability[i] : 1;  // a mode: fainter the less likely
        ctx.beginPath();
        for (let j = 0; j < h; j++) { const [px, py] = toCanvas(f.mean[2 * (base + j)], f.mean[2 * (base + j) + 1]);
          if (j === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py); }
        ctx.strokeStyle = f.colour; ctx.lineWidth = f.track[i] === state.selected ? 2.5 : 1; ctx.stroke();
        for (let j = 0; j < h; j++) {
          const m = 2 * (base + j), c = 3 * (base + j);
          if (state.sigma1) ellipse(f.mean[m], f.mean[m + 1], f.cov[c], f.cov[c + 1], f.cov[c + 2], 1, f.colour, false);
          if (state.sigma2) ellipse(f.mean[m], f.mean[m + 1], f.cov[c], f.cov[c + 1], f.cov[c + 2], 2, f.colour, true);
        }
      }
    }
    ctx.globalAlpha = 1;
  }
  function planStep(p, frame) {
    const k = latestAtOrBefore(p.frames, frame);
    return (k < 0 || frame > p.frames[p.frames.length - 1]) ? -1 : k;
  }
  function drawPlan(frame) {
    if (state.plan < 0) return;
    const p = plans[state.plan], k = planStep(p, frame);
    if (k < 0) return;
    ctx.strokeStyle = COLOURS.ev; ctx.lineWidth = 1.5;
    polyline(p.ev.subarray(0, 2 * (k + 1))); ctx.stroke();
    const steps = p.plan.shape[0];
    if (k < steps) {
      const h1 = p.plan.shape[1];
      polyline(p.plan.subarray(2 * k * h1, 2 * (k + 1) * h1)); ctx.lineWidth = 2.5; ctx.stroke();
      const [nv, nh] = [p.forecast.shape[1], p.forecast.shape[2]];
      ctx.fillStyle = COLOURS.planForecast;
      for (let i = 0; i < nv; i++) for (let j = 0; j < nh; j += 5) {
        const at = 2 * ((k * nv + i) * nh + j);
        if (!isFinite(p.forecast[at])) continue;
        const [px, py] = toCanvas(p.forecast[at], p.forecast[at + 1]);
        ctx.fillRect(px - 1.5, py - 1.5, 3, 3);
      }
    }
    box(p.ev[2 * k], p.ev[2 * k + 1], p.heading[k], p.size[0], p.size[1], COLOURS.ev, "#000000");
  }
  function vehicleAt(row) {
    const t = track[row];
    return {t, x: vx[row], y: vy[row], heading: vheading[row] / v.heading_scale, speed: vspeed[row] / v.speed_scale,
            lane: vlane[row], length: lengths[t], width: widths[t], cls: v.classes[classIndex[t]]};
  }
  function draw() {
    const i = state.index, frame = frames[i];
    const plan = state.plan >= 0 ? plans[state.plan] : null;
    const replaced = plan && planStep(plan, frame) >= 0 ? plan.trackId : null;
    if (state.follow && state.selected >= 0) {
      for (let r = offsets[i]; r < offsets[i + 1]; r++) if (track[r] === state.selected) { state.cx = vx[r]; state.cy = vy[r]; }
    }
    ctx.fillStyle = COLOURS.background; ctx.fillRect(0, 0, canvas.width, canvas.height);
    drawRoad();
    for (let r = offsets[i]; r < offsets[i + 1]; r++) {
      const a = vehicleAt(r);
      if (replaced !== null && ids[a.t] === replaced) continue;  // the EV has taken its place
      box(a.x, a.y, a.heading, a.length, a.width, COLOURS.classes[a.cls] || COLOURS.other,
          a.t === state.selected ? COLOURS.selected : null);
    }
    drawForecasts(frame, replaced === null ? -1 : ids.indexOf(replaced));
    drawPlan(frame);
    label.textContent = `frame ${frame}  t = ${(frame / data.meta.frame_rate).toFixed(2)} s`;
    slider.value = String(i);
    showInfo();
  }
  function showInfo() {
    const lines = [];
    const i = state.index;
    for (let r = offsets[i]; r < offsets[i + 1]; r++) {
      if (track[r] !== state.selected) continue;
      const a = vehicleAt(r);
      lines.push(`vehicle ${ids[a.t]} (${a.cls}, ${a.length.toFixed(1)} × ${a.width.toFixed(1)} m)`,
                 `speed ${a.speed.toFixed(1)} m/s (${(3.6 * a.speed).toFixed(0)} km/h)`,
                 `${data.meta.format === "highd" ? "lane" : "lanelet"} ${a.lane}`,
                 `x ${a.x.toFixed(1)} m, y ${a.y.toFixed(1)} m, heading ${(a.heading * 180 / Math.PI).toFixed(1)}°`);
    }
    if (state.plan >= 0) {
      const p = plans[state.plan], k = planStep(p, frames[i]);
      if (k >= 0 && k < p.collision.length) {
        const m = (key) => (p.metrics[key][k] === null ? "none" : p.metrics[key][k].toFixed(2));
        lines.push(`plan ${p.name} (${p.world} world), step ${k}: TTC ${m("ttc_s")} s, distance to plan ` +
                   `${m("plan_distance_m")} m, clearance ${m("clearance_m")} m` +
                   (p.collision[k] ? (p.atFault[k] ? ", COLLISION (EV at fault)" : ", collision (not at fault)") : ""));
      }
    }
    info.textContent = lines.join("\n") || "click a vehicle";
  }

  // -- controls --------------------------------------------------------------------------------------
  function seek(i) { state.index = Math.max(0, Math.min(frames.length - 1, i | 0)); draw(); }
  function tick(now) {
    if (state.playing) {
      const dt = (now - state.last) / 1000;
      state.carry += dt * state.speed * data.meta.frame_rate / data.meta.every;
      const steps = Math.floor(state.carry);
      if (steps > 0) { state.carry -= steps; seek(state.index + steps >= frames.length ? 0 : state.index + steps); }
    }
    state.last = now;
    requestAnimationFrame(tick);
  }
  function resize() {
    canvas.width = window.innerWidth;
    canvas.height = Math.max(window.innerHeight - document.getElementById("controls").offsetHeight, 200);
  }
  function select(px, py) {
    const [x, y] = toWorld(px, py);
    state.selected = -1;
    for (let r = offsets[state.index]; r < offsets[state.index + 1]; r++) {
      const a = vehicleAt(r), c = Math.cos(a.heading), s = Math.sin(a.heading);
      const along = (x - a.x) * c + (y - a.y) * s, across = -(x - a.x) * s + (y - a.y) * c;
      if (Math.abs(along) <= a.length / 2 + 1 && Math.abs(across) <= a.width / 2 + 1) state.selected = a.t;
    }
    draw();
  }
  function wire() {
    slider.max = String(frames.length - 1);
    slider.addEventListener("input", () => seek(Number(slider.value)));
    document.getElementById("play").addEventListener("click", (e) => {
      state.playing = !state.playing; e.target.textContent = state.playing ? "pause" : "play"; });
    document.getElementById("speed").addEventListener("change", (e) => { state.speed = Number(e.target.value); });
    document.getElementById("follow").addEventListener("change", (e) => { state.follow = e.target.checked; draw(); });
    document.getElementById("sigma1").addEventListener("change", (e) => { state.sigma1 = e.target.checked; draw(); });
    document.getElementById("sigma2").addEventListener("change", (e) => { state.sigma2 = e.target.checked; draw(); });
    const layers = document.getElementById("layers");
    forecasts.forEach((f, n) => {
      const box = document.createElement("label");
      box.innerHTML = `<input type="checkbox" checked data-layer="${n}"> <span style="color:${f.colour}">■</span> ${f.name}`;
      box.querySelector("input").addEventListener("change", (e) => { f.on = e.target.checked; draw(); });
      layers.appendChild(box);
    });
    const planSelect = document.getElementById("plan");
    plans.forEach((p, n) => { const o = document.createElement("option"); o.value = String(n);
      o.textContent = `${p.name} (${p.world})`; planSelect.appendChild(o); });
    planSelect.value = String(state.plan);
    planSelect.addEventListener("change", (e) => { state.plan = Number(e.target.value); draw(); });
    let drag = null;
    canvas.addEventListener("mousedown", (e) => { drag = {x: e.offsetX, y: e.offsetY, cx: state.cx, cy: state.cy, moved: false}; });
    canvas.addEventListener("mousemove", (e) => {
      if (!drag) return;
      const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
      state.cx = drag.cx - dx / state.scale; state.cy = drag.cy + dy / state.scale; draw();
    });
    canvas.addEventListener("mouseup", (e) => { if (drag && !drag.moved) select(e.offsetX, e.offsetY); drag = null; });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      const [x, y] = toWorld(e.offsetX, e.offsetY), factor = Math.exp(-e.deltaY * 0.0015);
      state.scale *= factor; state.cx = x - (x - state.cx) / factor; state.cy = y - (y - state.cy) / factor; draw();
    }, {passive: false});
    window.addEventListener("resize", () => { resize(); draw(); });
  }

  resize(); fit(); wire(); draw();
  requestAnimationFrame((now) => { state.last = now; tick(now); });

  // for tests and scripting: seek, place the view, read where a world point is drawn
  window.povlView = {
    ready: true, colours: COLOURS, frameCount: frames.length,
    seek, frame: () => frames[state.index],
    indexOfFrame: (frame) => latestAtOrBefore(frames, frame),
    setView: (cx, cy, scale) => { state.cx = cx; state.cy = cy; state.scale = scale; draw(); },
    setForecasts: (on) => { forecasts.forEach((f) => { f.on = on; }); draw(); },
    select: (trackIndex) => { state.selected = trackIndex; draw(); },
    setPlan: (index) => { state.plan = index; document.getElementById("plan").value = String(index); draw(); },
    planPosition: () => {  // the EV's drawn position [m] at the current frame (null: no plan step here)
      if (state.plan < 0) return null;
      const p = plans[state.plan], k = planStep(p, frames[state.index]);
      return k < 0 ? null : [p.ev[2 * k], p.ev[2 * k + 1]];
    },
    toPage: (x, y) => { const [px, py] = toCanvas(x, y), rect = canvas.getBoundingClientRect();
      return [rect.left + px, rect.top + py]; },
  };
})();
