// workcell monitor page: draws the JSON snapshots and PNG frames pushed on /ws.
// The server computes every position (arm points in mm, obstacle outlines in mm and
// camera pixels); this script only projects and draws them.  Its state is mirrored in
// data-* attributes of <body> so a test (or a person with the inspector) can read it.
"use strict";

const REACH_MM = 380;  // upper arm + forearm, for the scale of the views
const BENCH_Z_MM = -225;
const body = document.body;
let frame = null;      // the latest camera frame (ImageBitmap)
let snapshot = null;   // the latest state
let updates = 0;

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "blob";
  ws.onopen = () => setLink(true);
  ws.onclose = () => { setLink(false); setTimeout(connect, 1000); };
  ws.onmessage = async (event) => {
    if (typeof event.data === "string") {
      snapshot = JSON.parse(event.data);
      updates += 1;
      draw();
    } else {
      frame = await createImageBitmap(event.data);
      if (snapshot) drawCamera(snapshot);  // its snapshot may have been drawn already
    }
  };
}

function setLink(up) {
  body.dataset.connected = String(up);
  const link = document.getElementById("link");
  link.textContent = up ? "live" : "disconnected";
  link.className = "badge " + (up ? "up" : "down");
}

function draw() {
  const s = snapshot;
  const arm = s.arm;
  body.dataset.updates = String(updates);
  body.dataset.frames = String(s.camera.frames_seen);
  body.dataset.obstacles = String(s.obstacles.length);
  body.dataset.pathId = String(s.path.path_id);
  body.dataset.pathMoves = String(s.path.moves.length);
  body.dataset.blocked = String(s.slice ? s.slice.blocked_total : 0);
  if (arm) {
    [body.dataset.theta1, body.dataset.theta2, body.dataset.theta3] = arm.q_deg.map(String);
    body.dataset.mode = arm.mode;
    document.getElementById("arm-text").textContent =
      `arm θ = (${arm.q_deg.map((v) => v.toFixed(1)).join(", ")})°  ${arm.mode}` +
      `  path ${arm.path_id} move ${arm.move}`;
  }
  drawAlive(s.alive);
  drawCamera(s);
  drawTop(s);
  drawSide(s);
  drawSlice(s);
  drawEvents(s.events);
  drawReplans(s);
}

function drawAlive(alive) {
  const box = document.getElementById("alive");
  box.replaceChildren(...Object.entries(alive).map(([party, up]) => {
    const b = document.createElement("span");
    b.className = "badge " + (up ? "up" : "down");
    b.textContent = party;
    b.dataset.party = party;
    b.dataset.alive = String(up);
    return b;
  }));
}

function polygon(ctx, points, map) {
  ctx.beginPath();
  points.forEach((p, i) => {
    const [x, y] = map(p);
    if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
  });
  ctx.closePath();
}

function polyline(ctx, points, map) {
  ctx.beginPath();
  points.forEach((p, i) => {
    const [x, y] = map(p);
    if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
  });
}

function label(ctx, text, x, y, color = "#333") {
  ctx.fillStyle = color;
  ctx.font = "11px sans-serif";
  ctx.fillText(text, x, y);
}

function drawCamera(s) {
  const canvas = document.getElementById("camera");
  const ctx = canvas.getContext("2d");
  const sx = canvas.width / s.camera.width_px;
  const sy = canvas.height / s.camera.height_px;
  ctx.imageSmoothingEnabled = false;
  if (frame) ctx.drawImage(frame, 0, 0, canvas.width, canvas.height);
  else { ctx.fillStyle = "#ddd"; ctx.fillRect(0, 0, canvas.width, canvas.height); }
  ctx.strokeStyle = "#e01010";
  ctx.lineWidth = 2;
  ctx.setLineDash([6, 3]);
  for (const o of s.obstacles) {
    polygon(ctx, o.outline_px, ([u, v]) => [(u + 0.5) * sx, (v + 0.5) * sy]);
    ctx.stroke();
    const [u, v] = o.outline_px[0];
    label(ctx, `${o.name} (ground truth)`, (u + 0.5) * sx + 4, (v + 0.5) * sy, "#e01010");
  }
  ctx.setLineDash([]);
  label(ctx, `frame ${s.camera.frame_seq ?? "-"}`, 6, 14, "#06c");
}

// Top view: X to the right, Y up the canvas, as the camera sees the bench (its image
// rows run down from the far edge of the field).
function topMap(canvas) {
  const k = canvas.height / (2.1 * REACH_MM);
  return ([x, y]) => [canvas.width / 2 + x * k, canvas.height / 2 - y * k];
}

function drawTop(s) {
  const canvas = document.getElementById("top");
  const ctx = canvas.getContext("2d");
  const map = topMap(canvas);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const [cx, cy] = map([0, 0]);
  const k = canvas.height / (2.1 * REACH_MM);
  ctx.strokeStyle = "#ccc";
  ctx.beginPath(); ctx.arc(cx, cy, REACH_MM * k, 0, 2 * Math.PI); ctx.stroke();
  const [x0, x1, y0, y1] = s.camera.bounds_mm;
  ctx.fillStyle = "rgba(0,0,0,0.06)";
  polygon(ctx, [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], map); ctx.fill();
  label(ctx, "camera field", ...map([x1 - 20, y1]), "#888");
  ctx.strokeStyle = "#e01010"; ctx.lineWidth = 2;
  for (const o of s.obstacles) { polygon(ctx, o.outline_mm, map); ctx.stroke(); }
  drawPath(ctx, s.path.moves.map((m) => [m.foretip_mm[0], m.foretip_mm[1]]), s.path.moves, map);
  if (s.arm) drawArm(ctx, s.arm.points_mm.map(([x, y]) => [x, y]), map);
}

function drawPath(ctx, points, moves, map) {
  if (!points.length) return;
  ctx.strokeStyle = "#f08000"; ctx.lineWidth = 1.5;
  polyline(ctx, points, map); ctx.stroke();
  ctx.fillStyle = "#f08000";
  points.forEach((p, i) => {
    const [x, y] = map(p);
    if (moves[i].vital) ctx.fillRect(x - 3.5, y - 3.5, 7, 7);
    else { ctx.beginPath(); ctx.arc(x, y, 2, 0, 2 * Math.PI); ctx.fill(); }
  });
}

function drawArm(ctx, points, map) {
  ctx.strokeStyle = "#1a5fd0"; ctx.lineWidth = 5; ctx.lineCap = "round";
  polyline(ctx, points, map); ctx.stroke();
  ctx.fillStyle = "#0b2f70";
  for (const p of points) { const [x, y] = map(p); ctx.beginPath(); ctx.arc(x, y, 3.5, 0, 2 * Math.PI); ctx.fill(); }
  ctx.lineWidth = 1;
}

// Side view: distance from the base axis along a heading θ1, and height.
function inPlane([x, y, z], t1Deg) {
  const t1 = (t1Deg * Math.PI) / 180;
  return [x * Math.cos(t1) + y * Math.sin(t1), z];
}

function drawSide(s) {
  const canvas = document.getElementById("side");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const k = canvas.width / (1.6 * REACH_MM);
  const map = ([r, z]) => [canvas.width * 0.3 + r * k, canvas.height * 0.42 - z * k];
  ctx.strokeStyle = "#8a6d3b"; ctx.lineWidth = 2;
  polyline(ctx, [[-REACH_MM, BENCH_Z_MM], [REACH_MM, BENCH_Z_MM]], map); ctx.stroke();
  label(ctx, "bench", ...map([-0.45 * REACH_MM, BENCH_Z_MM - 18]), "#8a6d3b");
  const moves = s.path.moves;
  drawPath(ctx, moves.map((m) => inPlane(m.foretip_mm, m.q_deg[0])), moves, map);
  if (s.arm) drawArm(ctx, s.arm.points_mm.map((p) => inPlane(p, s.arm.q_deg[0])), map);
}

function drawSlice(s) {
  const canvas = document.getElementById("slice");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const sl = s.slice;
  const title = document.getElementById("slice-title");
  if (!sl) {
    title.textContent = "θ2–θ3 slice of BLOCKED units: nothing BLOCKED";
    label(ctx, "no BLOCKED transfer with obstacles yet", 10, 20, "#888");
    return;
  }
  title.textContent = `θ2–θ3 slice of BLOCKED units at θ1 = ${sl.t1_deg}°` +
    ` (${sl.blocked_in_slice} here, ${sl.blocked_total} in all)`;
  const [t2lo, t2hi] = sl.t2_range_deg, [t3lo, t3hi] = sl.t3_range_deg;
  const margin = 28;
  const w = canvas.width - margin - 6, h = canvas.height - margin - 6;
  const map = ([t2, t3]) => [margin + ((t3 - t3lo) / (t3hi - t3lo)) * w,
                             6 + h - ((t2 - t2lo) / (t2hi - t2lo)) * h];
  const cw = (sl.step_deg / (t3hi - t3lo)) * w, ch = (sl.step_deg / (t2hi - t2lo)) * h;
  sl.rows.forEach((row, i) => {
    for (let j = 0; j < row.length; j++) {
      const [x, y] = map([t2lo + i * sl.step_deg, t3lo + j * sl.step_deg]);
      ctx.fillStyle = row[j] === "1" ? "#333" : "#e8f1e8";
      ctx.fillRect(x - cw / 2, y - ch / 2, cw + 0.5, ch + 0.5);
    }
  });
  label(ctx, `θ3 ${t3lo}…${t3hi}°`, margin, canvas.height - 4);
  ctx.save(); ctx.translate(12, canvas.height / 2 + 30); ctx.rotate(-Math.PI / 2);
  label(ctx, `θ2 ${t2lo}…${t2hi}°`, 0, 0); ctx.restore();
  const moves = s.path.moves;
  drawPath(ctx, moves.map((m) => [m.q_deg[1], m.q_deg[2]]), moves, map);
  if (s.arm) {
    const [x, y] = map([s.arm.q_deg[1], s.arm.q_deg[2]]);
    ctx.fillStyle = "#1a5fd0"; ctx.beginPath(); ctx.arc(x, y, 5, 0, 2 * Math.PI); ctx.fill();
  }
}

function drawEvents(events) {
  const pre = document.getElementById("events");
  const atBottom = pre.scrollTop + pre.clientHeight >= pre.scrollHeight - 4;
  pre.textContent = events.map((e) => {
    const t = new Date(e.t * 1000).toISOString().slice(11, 23);
    return `${t} ${e.source.padEnd(8)} ${e.text}`;
  }).join("\n");
  if (atBottom) pre.scrollTop = pre.scrollHeight;
}

function drawReplans(s) {
  const fmt = (v) => (v === null || v === undefined ? "–" : v.toFixed(0));
  document.getElementById("replan-summary").textContent =
    `worst latency ${fmt(s.replan_latency_ms_max)} ms; collisions (sim truth) ${s.collisions}`;
  const tbody = document.querySelector("#replans tbody");
  tbody.replaceChildren(...s.replans.slice().reverse().map((r) => {
    const tr = document.createElement("tr");
    const path = r.by_task ? "by task" : (r.new_path_id ?? "…");
    for (const v of [r.seq, r.reason, path, fmt(r.latency_ms), fmt(r.eof_latency_ms)]) {
      const td = document.createElement("td"); td.textContent = String(v); tr.append(td);
    }
    return tr;
  }));
}

connect();
