// jaxmobman teleop page: a virtual joystick (pointer, keyboard arrows, Gamepad API) and a live top
// view of the robot, talking protocol v1 with the server over a WebSocket (jaxmobman/teleop/protocol.py).
"use strict";

const PROTOCOL = 1;
const SEND_EVERY_MS = 20; // joystick messages at most 50 per second...
const HEARTBEAT_MS = 250; // ...and at least 4, so a held stick stays held
const PLOT_SAMPLES = 400;
const PATH_POINTS = 20000;
const SCALE = 60; // world view: pixels per metre

const $ = (id) => document.getElementById(id);
const teleop = {
  // Read by the browser test (tests/test_teleop_browser.py).
  connected: false,
  welcome: null,
  lastState: null,
  statesReceived: 0,
  framesDrawn: 0,
  lastRecorded: null,
  errors: [],
  stick: { x: 0, y: 0 },
};
window.teleop = teleop;

let ws = null;
let platformPath = [];
let eePath = [];
let plot = { cmd: [], filt: [], alpha: [], beta: [] };
let lastStep = -1;
let lastSent = { x: NaN, y: NaN, t: 0 };
const keys = new Set();
let pointerStick = { x: 0, y: 0, active: false };

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
  ws = new WebSocket(url);
  ws.onopen = () => {
    ws.send(JSON.stringify({ v: PROTOCOL, type: "hello", client: "jaxmobman-page" }));
  };
  ws.onmessage = (event) => handle(JSON.parse(event.data));
  ws.onclose = (event) => {
    teleop.connected = false;
    setStatus(`disconnected (${event.code}${event.reason ? ": " + event.reason : ""})`);
  };
  ws.onerror = () => setStatus("connection error");
}

function setStatus(text) {
  $("status").textContent = text;
}

function showMessage(text, isError) {
  const el = $("message");
  el.textContent = text;
  el.style.color = isError ? "#a00" : "#060";
}

function handle(msg) {
  if (msg.type === "welcome") {
    teleop.welcome = msg;
    teleop.connected = true;
    setStatus(`connected: session ${msg.session}, tier ${msg.tier}, ${Math.round(1 / msg.dt)} Hz control`);
  } else if (msg.type === "state") {
    if (msg.step < lastStep) {
      platformPath = [];
      eePath = [];
    }
    lastStep = msg.step;
    teleop.lastState = msg;
    teleop.statesReceived += 1;
    platformPath.push([msg.q[2], msg.q[3]]);
    eePath.push(msg.xi);
    if (platformPath.length > PATH_POINTS) {
      platformPath.shift();
      eePath.shift();
    }
    push(plot.cmd, msg.speed_cmd);
    push(plot.filt, msg.speed_filtered);
    push(plot.alpha, msg.alpha);
    push(plot.beta, msg.beta);
    updateReadout(msg);
  } else if (msg.type === "error") {
    teleop.errors.push(msg.error);
    showMessage(msg.error, true);
  } else if (msg.type === "recorded") {
    teleop.lastRecorded = msg;
    showMessage(`saved ${msg.steps} steps to ${msg.path}`, false);
  } else if (msg.type === "recording") {
    showMessage("recording: the robot starts at rest where it stands", false);
  }
}

function push(series, value) {
  series.push(value);
  if (series.length > PLOT_SAMPLES) series.shift();
}

function updateReadout(s) {
  $("active").textContent = s.active;
  $("beta").textContent = s.beta.toFixed(2);
  $("alpha").textContent = s.alpha.toFixed(3);
  $("time").textContent = `${s.t.toFixed(2)} s`;
  $("latency").textContent = `${(1e3 * s.step_s).toFixed(3)} ms (p99 ${(1e3 * s.step_p99_s).toFixed(3)} ms)`;
  $("missed").textContent = `${s.missed_deadlines}` + (s.lost_periods ? ` (${s.lost_periods} periods lost)` : "");
  $("dropped").textContent = `${s.dropped_frames}`;
  $("recording").textContent = s.recording ? `yes, ${s.recorded_steps} steps` : "no";
  $("record").classList.toggle("on", s.recording);
  $("record").textContent = s.recording ? "Stop recording" : "Record";
  $("pause").classList.toggle("on", s.paused);
  $("pause").textContent = s.paused ? "Resume" : "Pause";
}

// ---------------------------------------------------------------------------------------------
// Input: pointer joystick, arrow keys, gamepad
// ---------------------------------------------------------------------------------------------

function stickFromPointer(event) {
  const canvas = $("joystick");
  const rect = canvas.getBoundingClientRect();
  const cx = rect.left + rect.width / 2;
  const cy = rect.top + rect.height / 2;
  const radius = rect.width / 2 - 10;
  let x = (event.clientX - cx) / radius;
  let y = -(event.clientY - cy) / radius;
  const n = Math.hypot(x, y);
  if (n > 1) {
    x /= n;
    y /= n;
  }
  return { x, y };
}

function setupJoystick() {
  const canvas = $("joystick");
  canvas.addEventListener("pointerdown", (event) => {
    canvas.setPointerCapture(event.pointerId);
    pointerStick = { ...stickFromPointer(event), active: true };
  });
  canvas.addEventListener("pointermove", (event) => {
    if (pointerStick.active) pointerStick = { ...stickFromPointer(event), active: true };
  });
  const release = () => {
    pointerStick = { x: 0, y: 0, active: false };
  };
  canvas.addEventListener("pointerup", release);
  canvas.addEventListener("pointercancel", release);
  window.addEventListener("keydown", (event) => {
    if (event.key.startsWith("Arrow")) {
      keys.add(event.key);
      event.preventDefault();
    }
  });
  window.addEventListener("keyup", (event) => keys.delete(event.key));
  window.addEventListener("blur", () => keys.clear());
}

function gamepadStick() {
  if (!navigator.getGamepads) return null;
  for (const pad of navigator.getGamepads()) {
    if (!pad || pad.axes.length < 2) continue;
    const x = pad.axes[0];
    const y = -pad.axes[1];
    if (Math.hypot(x, y) > 0.1) return { x: Math.max(-1, Math.min(1, x)), y: Math.max(-1, Math.min(1, y)) };
  }
  return null;
}

function currentStick() {
  if (pointerStick.active) return pointerStick;
  if (keys.size) {
    let x = (keys.has("ArrowRight") ? 1 : 0) - (keys.has("ArrowLeft") ? 1 : 0);
    let y = (keys.has("ArrowUp") ? 1 : 0) - (keys.has("ArrowDown") ? 1 : 0);
    const n = Math.hypot(x, y);
    if (n > 1) {
      x /= n;
      y /= n;
    }
    return { x, y };
  }
  return gamepadStick() || { x: 0, y: 0 };
}

function sendStick(now) {
  const stick = currentStick();
  teleop.stick = stick;
  if (!ws || ws.readyState !== WebSocket.OPEN || !teleop.connected) return;
  const changed = stick.x !== lastSent.x || stick.y !== lastSent.y;
  if ((changed && now - lastSent.t >= SEND_EVERY_MS) || now - lastSent.t >= HEARTBEAT_MS) {
    ws.send(JSON.stringify({ v: PROTOCOL, type: "joystick", x: stick.x, y: stick.y }));
    lastSent = { x: stick.x, y: stick.y, t: now };
  }
}

function send(msg) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ v: PROTOCOL, ...msg }));
}

function setupButtons() {
  $("pause").addEventListener("click", () => send({ type: "pause", paused: !(teleop.lastState && teleop.lastState.paused) }));
  $("reset").addEventListener("click", () => send({ type: "reset" }));
  $("record").addEventListener("click", () =>
    send({ type: "record", action: teleop.lastState && teleop.lastState.recording ? "stop" : "start" })
  );
  const world = $("world");
  const toWorld = (event) => {
    const rect = world.getBoundingClientRect();
    const px = ((event.clientX - rect.left) / rect.width) * world.width;
    const py = ((event.clientY - rect.top) / rect.height) * world.height;
    const c = viewCentre();
    return { x: c.x + (px - world.width / 2) / SCALE, y: c.y - (py - world.height / 2) / SCALE };
  };
  world.addEventListener("click", (event) => {
    const p = toWorld(event);
    send(event.shiftKey ? { type: "remove_obstacle", x: p.x, y: p.y } : { type: "add_obstacle", x: p.x, y: p.y });
  });
  world.addEventListener("contextmenu", (event) => {
    event.preventDefault();
    const p = toWorld(event);
    send({ type: "remove_obstacle", x: p.x, y: p.y });
  });
}

// ---------------------------------------------------------------------------------------------
// Drawing
// ---------------------------------------------------------------------------------------------

let centre = { x: 0, y: 0 };

function viewCentre() {
  return centre;
}

function drawWorld() {
  const canvas = $("world");
  const ctx = canvas.getContext("2d");
  const s = teleop.lastState;
  const w = teleop.welcome;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!s || !w) return;
  // Keep the platform in the middle third of the view.
  const margin = canvas.width / (3 * SCALE);
  if (Math.abs(s.q[2] - centre.x) > margin) centre.x = s.q[2] - Math.sign(s.q[2] - centre.x) * margin;
  if (Math.abs(s.q[3] - centre.y) > margin) centre.y = s.q[3] - Math.sign(s.q[3] - centre.y) * margin;
  const X = (x) => canvas.width / 2 + (x - centre.x) * SCALE;
  const Y = (y) => canvas.height / 2 - (y - centre.y) * SCALE;
  // grid, 1 m
  ctx.strokeStyle = "#eee";
  ctx.lineWidth = 1;
  const half = canvas.width / (2 * SCALE);
  for (let gx = Math.floor(centre.x - half); gx <= centre.x + half; gx++) {
    ctx.beginPath();
    ctx.moveTo(X(gx), 0);
    ctx.lineTo(X(gx), canvas.height);
    ctx.stroke();
  }
  for (let gy = Math.floor(centre.y - half); gy <= centre.y + half; gy++) {
    ctx.beginPath();
    ctx.moveTo(0, Y(gy));
    ctx.lineTo(canvas.width, Y(gy));
    ctx.stroke();
  }
  // paths
  const path = (points, colour, width) => {
    if (points.length < 2) return;
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.beginPath();
    ctx.moveTo(X(points[0][0]), Y(points[0][1]));
    for (const p of points) ctx.lineTo(X(p[0]), Y(p[1]));
    ctx.stroke();
  };
  path(platformPath, "#999", 1.5);
  path(eePath, "#2e86de", 2);
  // obstacles, with the distance at which they start to act on the platform
  for (const [ox, oy] of s.obstacles) {
    ctx.fillStyle = "#27ae60";
    ctx.beginPath();
    ctx.arc(X(ox), Y(oy), 5, 0, 2 * Math.PI);
    ctx.fill();
    ctx.strokeStyle = "rgba(39, 174, 96, 0.35)";
    ctx.beginPath();
    ctx.arc(X(ox), Y(oy), (w.robot.platform_radius + w.obstacle_influence) * SCALE, 0, 2 * Math.PI);
    ctx.stroke();
  }
  // platform
  const [qb1, qb2, x, y, th] = s.q;
  const obstacleActive = s.active === "obstacle";
  ctx.fillStyle = obstacleActive ? "rgba(231, 76, 60, 0.35)" : "rgba(52, 73, 94, 0.25)";
  ctx.strokeStyle = "#34495e";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(X(x), Y(y), w.robot.platform_radius * SCALE, 0, 2 * Math.PI);
  ctx.fill();
  ctx.stroke();
  const c = Math.cos(th);
  const sn = Math.sin(th);
  const b = w.robot.half_track;
  const r = w.robot.wheel_radius;
  ctx.lineWidth = 6;
  ctx.strokeStyle = "#222";
  for (const side of [-1, 1]) {
    const wx = x - side * b * sn;
    const wy = y + side * b * c;
    ctx.beginPath();
    ctx.moveTo(X(wx - r * c), Y(wy - r * sn));
    ctx.lineTo(X(wx + r * c), Y(wy + r * sn));
    ctx.stroke();
  }
  // arm
  const [mx, my] = w.robot.arm_mount;
  const [l1, l2] = w.robot.link_lengths;
  const j0 = [x + mx * c - my * sn, y + mx * sn + my * c];
  const j1 = [j0[0] + l1 * Math.cos(th + qb1), j0[1] + l1 * Math.sin(th + qb1)];
  const j2 = [j1[0] + l2 * Math.cos(th + qb1 + qb2), j1[1] + l2 * Math.sin(th + qb1 + qb2)];
  ctx.strokeStyle = "#3b5bdb";
  ctx.lineWidth = 5;
  ctx.beginPath();
  ctx.moveTo(X(j0[0]), Y(j0[1]));
  ctx.lineTo(X(j1[0]), Y(j1[1]));
  ctx.lineTo(X(j2[0]), Y(j2[1]));
  ctx.stroke();
  ctx.fillStyle = "#e67e22";
  ctx.beginPath();
  ctx.arc(X(s.xi[0]), Y(s.xi[1]), 6, 0, 2 * Math.PI);
  ctx.fill();
  // filtered set-point
  ctx.strokeStyle = "#c0392b";
  ctx.lineWidth = 1.5;
  const [rx, ry] = s.xi_ref;
  ctx.beginPath();
  ctx.moveTo(X(rx) - 6, Y(ry));
  ctx.lineTo(X(rx) + 6, Y(ry));
  ctx.moveTo(X(rx), Y(ry) - 6);
  ctx.lineTo(X(rx), Y(ry) + 6);
  ctx.stroke();
  // caption
  ctx.fillStyle = "#222";
  ctx.font = "13px system-ui, sans-serif";
  ctx.fillText(`active: ${s.active}   beta ${s.beta.toFixed(2)}   alpha ${s.alpha.toFixed(3)}`, 10, 18);
  if (s.paused) ctx.fillText("PAUSED", 10, 36);
  if (s.recording) {
    ctx.fillStyle = "#c0392b";
    ctx.beginPath();
    ctx.arc(canvas.width - 20, 20, 8, 0, 2 * Math.PI);
    ctx.fill();
  }
}

function drawPlot(id, series, colours, labels, ymax) {
  const canvas = $(id);
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const top = Math.max(ymax, ...series.flat(), 1e-6);
  series.forEach((values, k) => {
    ctx.strokeStyle = colours[k];
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    values.forEach((v, i) => {
      const px = (i / (PLOT_SAMPLES - 1)) * canvas.width;
      const py = canvas.height - 4 - (v / top) * (canvas.height - 18);
      if (i === 0) ctx.moveTo(px, py);
      else ctx.lineTo(px, py);
    });
    ctx.stroke();
    ctx.fillStyle = colours[k];
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillText(labels[k], 6 + 130 * k, 12);
  });
}

function frame(now) {
  sendStick(now);
  drawWorld();
  drawPlot("plot-speed", [plot.cmd, plot.filt], ["#2e86de", "#c0392b"], ["commanded |v*| [m/s]", "filtered |v*f|"], 0.1);
  drawPlot("plot-alpha", [plot.alpha, plot.beta], ["#222", "#8e44ad"], ["alpha", "beta"], 1.0);
  drawStick();
  teleop.framesDrawn += 1;
  requestAnimationFrame(frame);
}

function drawStick() {
  const canvas = $("joystick");
  const ctx = canvas.getContext("2d");
  const r = canvas.width / 2 - 10;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.strokeStyle = "#999";
  ctx.beginPath();
  ctx.arc(canvas.width / 2, canvas.height / 2, r, 0, 2 * Math.PI);
  ctx.stroke();
  const stick = teleop.stick;
  ctx.fillStyle = "#2b2d42";
  ctx.beginPath();
  ctx.arc(canvas.width / 2 + stick.x * r, canvas.height / 2 - stick.y * r, 22, 0, 2 * Math.PI);
  ctx.fill();
}

setupJoystick();
setupButtons();
connect();
requestAnimationFrame(frame);
