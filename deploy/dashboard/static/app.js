// The echodrive live page: draws the state the car streams, sends its controls.
// No build step and no CDN: the car may have no internet.
"use strict";

const TOKEN = new URLSearchParams(location.hash.slice(1)).get("token") || "";
const SEND_PERIOD_MS = 100; // manual commands while a key or stick is held (the dead man is 300 ms)
const CHART_S = 30;
const MAX_RANGE_M = 4.0;
const HALF_CONE = (7.5 * Math.PI) / 180; // the HC-SR04's 15 degrees
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"];
const MOTIONS = ["FORWARD", "STOP", "LEFT", "RIGHT", "SPIN_LEFT", "SPIN_RIGHT", "REVERSE", "MANUAL"];

const $ = (id) => document.getElementById(id);
const page = { ws: null, seq: 0, about: null, state: null, updates: 0, history: [], keys: new Set(), cap: 300 };
window.echodrive = page; // for the browser tests and for curious people

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  page.ws = ws;
  page.seq = 0;
  ws.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    if (msg.type === "about") {
      page.about = msg;
      $("model").textContent = `${msg.model} (${msg.algorithm})`;
    } else if (msg.type === "state") {
      page.state = msg;
      page.updates += 1;
      render(msg);
    }
  };
  ws.onclose = () => {
    $("link-state").textContent = "page disconnected: retrying";
    setTimeout(connect, 1000);
  };
}

function send(type, fields = {}) {
  if (!page.ws || page.ws.readyState !== WebSocket.OPEN) return false;
  page.seq += 1;
  page.ws.send(JSON.stringify({ token: TOKEN, seq: page.seq, type, ...fields }));
  return true;
}

function estop() {
  page.estopClickedAt = Date.now(); // the browser tests time the device's STOP from here
  send("estop");
}

function render(s) {
  const link = s.link || {};
  $("link-state").textContent = link.connected ? "connected" : link.url ? "reconnecting" : "starting";
  $("link-url").textContent = link.url || "";
  const lat = s.latency_us;
  $("latency").textContent = lat ? `${lat.p50.toFixed(0)} / ${lat.p99.toFixed(0)} us` : "-";
  const dev = link.watchdog_device;
  $("watchdog").textContent = `${link.watchdog_trips_host ?? "-"} / ${dev === null || dev === undefined ? "-" : dev ? "tripped" : "ok"}`;
  const c = link.counters || {};
  $("frames").textContent = `${link.frames_lost ?? "-"} / ${(c.crc_errors ?? 0) + (c.framing_errors ?? 0)} / ${link.frames_faulted ?? "-"}`;
  $("reconnects").textContent = link.reconnects ?? "-";
  $("recovery").textContent = link.recovery === null || link.recovery === undefined ? "off" : link.recovery;
  const refused = Object.values((s.page || {}).refused || {}).reduce((a, b) => a + b, 0);
  $("page").textContent = `${page.updates} / ${refused}`;
  const ctl = s.controls;
  $("estop-state").textContent = ctl.estop ? "E-STOP LATCHED" : "";
  $("estop-state").classList.toggle("latched", ctl.estop);
  $("clear-estop").hidden = !ctl.estop;
  document.querySelectorAll("[data-mode]").forEach((b) => b.classList.toggle("active", b.dataset.mode === ctl.mode));
  $("cap").max = ctl.max_duty_permille;
  page.cap = Math.min(page.cap, ctl.max_duty_permille);
  $("cap").value = page.cap;
  $("cap-value").textContent = page.cap;
  $("manual").textContent = ctl.drive ? `${ctl.drive[0]} / ${ctl.drive[1]}` : "-";
  if (s.cycle) {
    const cy = s.cycle;
    $("action").textContent = cy.acted_on ? cy.action : "frame refused";
    $("motion").textContent = cy.motion || "-";
    $("duty").textContent = cy.duty_permille.join(" / ");
    const names = (page.about && page.about.actions) || [];
    $("allowed").innerHTML = cy.allowed
      ? names.map((n, i) => `<span class="${cy.allowed[i] ? "allowed-yes" : "allowed-no"}">${n}</span>`).join("")
      : "-";
    drawSonar(cy);
    page.history.push({ t: performance.now() / 1000, ranges: cy.ranges_m, motion: cy.motion });
  }
  const cut = performance.now() / 1000 - CHART_S;
  while (page.history.length && page.history[0].t < cut) page.history.shift();
  drawChart();
}

function drawSonar(cy) {
  const cv = $("sonar");
  const g = cv.getContext("2d");
  const angles = (page.about && page.about.angles_deg) || [];
  const ox = cv.width / 2, oy = cv.height - 10, scale = (cv.height - 20) / MAX_RANGE_M;
  g.clearRect(0, 0, cv.width, cv.height);
  g.strokeStyle = "#333";
  for (let m = 1; m <= MAX_RANGE_M; m += 1) { g.beginPath(); g.arc(ox, oy, m * scale, Math.PI, 2 * Math.PI); g.stroke(); }
  angles.forEach((deg, i) => {
    const a = (deg * Math.PI) / 180; // counter-clockwise from the heading (up)
    const noEcho = cy.no_echo[i];
    const r = (noEcho ? MAX_RANGE_M : cy.ranges_m[i]) * scale;
    g.beginPath();
    g.moveTo(ox, oy);
    g.arc(ox, oy, r, -Math.PI / 2 - a - HALF_CONE, -Math.PI / 2 - a + HALF_CONE);
    g.closePath();
    g.fillStyle = cy.faulty[i] ? "#e33" : noEcho ? "rgba(100,170,130,0.15)" : cy.held[i] ? "#db4" : COLORS[i];
    g.globalAlpha = noEcho ? 1 : 0.75;
    g.fill();
    g.globalAlpha = 1;
    g.fillStyle = "#ccc";
    g.font = "11px sans-serif";
    const tx = ox + Math.sin(-a) * (r + 12), ty = oy - Math.cos(a) * (r + 12);
    g.fillText(noEcho ? "-" : cy.ranges_m[i].toFixed(2), tx - 12, Math.max(12, ty));
  });
  g.fillStyle = "#fff";
  g.fillRect(ox - 6, oy - 8, 12, 16);
}

function drawChart() {
  const cv = $("chart");
  const g = cv.getContext("2d");
  const w = cv.width, h = cv.height - 24, now = performance.now() / 1000;
  g.clearRect(0, 0, cv.width, cv.height);
  const x = (t) => w - ((now - t) / CHART_S) * w;
  const y = (m) => h - (Math.min(m, MAX_RANGE_M) / MAX_RANGE_M) * (h - 4);
  for (let i = 0; i < 7; i += 1) {
    g.strokeStyle = COLORS[i];
    g.beginPath();
    let pen = false;
    for (const p of page.history) {
      const m = p.ranges[i];
      if (m === null) { pen = false; continue; } // no echo: a gap
      if (pen) g.lineTo(x(p.t), y(m)); else g.moveTo(x(p.t), y(m));
      pen = true;
    }
    g.stroke();
  }
  for (const p of page.history) { // the motion as a band of colours along the bottom
    const k = MOTIONS.indexOf(p.motion);
    g.fillStyle = k < 0 ? "#555" : `hsl(${k * 45}, 60%, 50%)`;
    g.fillRect(x(p.t), h + 6, Math.max(2, w / (CHART_S * 20)), 14);
  }
}

function manualCommand() {
  let fwd = 0, turn = 0;
  const k = page.keys;
  if (k.has("w") || k.has("arrowup")) fwd += 1;
  if (k.has("s") || k.has("arrowdown")) fwd -= 1;
  if (k.has("a") || k.has("arrowleft")) turn += 1;
  if (k.has("d") || k.has("arrowright")) turn -= 1;
  const pad = [...(navigator.getGamepads ? navigator.getGamepads() : [])].find((p) => p && p.connected);
  $("gamepad").textContent = pad ? pad.id.slice(0, 24) : "none";
  if (pad && fwd === 0 && turn === 0) {
    const dead = (v) => (Math.abs(v) < 0.15 ? 0 : v);
    fwd = -dead(pad.axes[1] || 0);
    turn = -dead(pad.axes[0] || 0);
  }
  if (fwd === 0 && turn === 0) return null;
  const clamp = (v) => Math.max(-1, Math.min(1, v));
  return [Math.round(page.cap * clamp(fwd - turn / 2)), Math.round(page.cap * clamp(fwd + turn / 2))];
}

setInterval(() => {
  if (!page.state || page.state.controls.mode !== "manual") return;
  const cmd = manualCommand();
  if (cmd) send("drive", { left: cmd[0], right: cmd[1] });
}, SEND_PERIOD_MS);

document.addEventListener("keydown", (e) => {
  const key = e.key.toLowerCase();
  if (key === " ") { e.preventDefault(); estop(); return; }
  if (key === "p") send("mode", { mode: "policy" });
  else if (key === "m") send("mode", { mode: "manual" });
  else if (key === "escape") send("mode", { mode: "paused" });
  else page.keys.add(key);
  if (key.startsWith("arrow")) e.preventDefault();
});
document.addEventListener("keyup", (e) => page.keys.delete(e.key.toLowerCase()));
window.addEventListener("blur", () => page.keys.clear());
$("estop").addEventListener("click", estop);
$("clear-estop").addEventListener("click", () => send("clear_estop"));
document.querySelectorAll("[data-mode]").forEach((b) => b.addEventListener("click", () => send("mode", { mode: b.dataset.mode })));
$("cap").addEventListener("input", (e) => { page.cap = Number(e.target.value); $("cap-value").textContent = page.cap; });
connect();
