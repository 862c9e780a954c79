// The operator page: live state from GET /telemetry (Server-Sent Events), start and cancel an opening,
// the e-stop.  Plain JavaScript, no build step, no request leaves this service.
"use strict";

const TOKEN_KEY = "mrr-hil-token";        // sessionStorage: typed once, gone when the tab closes
const TELEMETRY_HZ = 10;
const $ = (id) => document.getElementById(id);
let currentTask = null;                   // the id of the task this page shows

function token() { return sessionStorage.getItem(TOKEN_KEY) || ""; }

function headers(withToken) {
  const h = { "Content-Type": "application/json" };
  if (withToken && token()) h["Authorization"] = "Bearer " + token();
  return h;
}

// Every error of the API is JSON {"error": ..., "detail": ...}: shown as it is.
async function api(method, path, body, withToken = true) {
  const r = await fetch(path, { method, headers: headers(withToken),
                                body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (e) { data = { error: text }; }
  if (!r.ok) {
    const detail = data && data.detail !== undefined
      ? (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail)) : "";
    throw new Error(`${r.status} ${(data && data.error) || r.statusText}${detail ? ": " + detail : ""}`);
  }
  return data;
}

function say(text, kind = "error") { const m = $("message"); m.textContent = text; m.dataset.kind = kind; }

const fmt = (x, digits = 2) => (x === null || x === undefined || Number.isNaN(x)) ? "–" : Number(x).toFixed(digits);
const deg = (rad, digits = 1) => (rad === null || rad === undefined) ? "–" : (rad * 180 / Math.PI).toFixed(digits);

// Token ------------------------------------------------------------------------------
function showToken() {
  const has = !!token();
  $("token-state").textContent = has ? "token kept for this session" : "no token: starting, cancelling and resetting need it";
  $("open").disabled = !has;
  $("estop-reset").disabled = !has;
  $("cancel").disabled = !has || !currentTask;
}

$("token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const v = $("token").value.trim();
  if (!v) { say("type the API token first (printed at the service's first start)"); return; }
  sessionStorage.setItem(TOKEN_KEY, v);
  $("token").value = "";
  say("", "info");
  showToken();
});
$("token-forget").addEventListener("click", () => { sessionStorage.removeItem(TOKEN_KEY); showToken(); });

// Actions ----------------------------------------------------------------------------
$("estop").addEventListener("click", async () => {
  try {
    // No token needed; sent where the page has one (a service run with estop_requires_token wants it).
    const r = await api("POST", "/estop", { reason: "operator page" }, true);
    showEstop(true, r.reason);
    say(r.aborted_task ? `e-stop latched; task ${r.aborted_task} aborted` : "e-stop latched", "info");
  } catch (e) { say("E-STOP FAILED: " + e.message); }
  refreshHealth();
});

$("estop-reset").addEventListener("click", async () => {
  try { await api("POST", "/estop/reset"); say("e-stop cleared", "info"); }
  catch (e) { say(e.message); }
  refreshHealth();
});

$("open-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const angle = Number($("target").value);
  try {
    const t = await api("POST", "/tasks/open-door", { target_angle_deg: angle });
    currentTask = t.id;
    showTask(t);
    say(`task ${t.id} started`, "info");
  } catch (e) { say(e.message); }
  showToken();
  refreshTasks();
});

$("cancel").addEventListener("click", async () => {
  if (!currentTask) return;
  try { showTask(await api("POST", `/tasks/${currentTask}/cancel`)); say(`cancelling ${currentTask}`, "info"); }
  catch (e) { say(e.message); }
});

// State ------------------------------------------------------------------------------
function showEstop(latched, reason) {
  const s = $("estop-state");
  s.dataset.latched = latched ? "true" : "false";
  s.textContent = latched ? `E-STOP LATCHED${reason ? " (" + reason + ")" : ""}` : "e-stop not latched";
}

function showTask(t) {
  if (!t) return;
  $("task-id").textContent = t.id;
  $("task-status").textContent = t.status;
  $("task-phase").textContent = t.phase || "–";
  $("task-door").textContent = t.door_angle_deg === null || t.door_angle_deg === undefined ? "–" : fmt(t.door_angle_deg, 1) + " deg";
  $("task-progress").value = t.progress || 0;
  if (t.estimate !== undefined) showEstimate(t.estimate);    // (telemetry's task has none: kept)
  $("cancel").disabled = !token() || t.status === undefined || !["queued", "running"].includes(t.status);
}

function showEstimate(e) {
  $("task-estimate").textContent = !e ? "–" :
    `r ${fmt(e.radius_m, 3)} m, h ${fmt(e.knob_height_m, 3)} m, base (${fmt(e.base_x_m, 3)}, ${fmt(e.base_y_m, 3)}) m`;
}

function showTelemetry(f) {
  const rows = f.joints.map((j) => `<tr><td>J${j.id}</td><td>${j.mode}</td><td>${deg(j.q, 2)}</td>` +
    `<td>${deg(j.qd, 2)}</td><td>${fmt(j.tau)}</td><td>${fmt(j.tau_cmd)}</td></tr>`);
  $("joints").tBodies[0].innerHTML = rows.join("");
  const b = f.base;
  $("base").textContent = b ? `x ${fmt(b.x, 3)} m, y ${fmt(b.y, 3)} m, yaw ${deg(b.yaw)} deg; ` +
    `command ${fmt(b.speed_cmd, 3)} m/s, ${deg(b.yaw_rate_cmd)} deg/s` : "no odometry yet";
  showEstop(f.estop, null);
  if (f.task) {
    currentTask = f.task.id;
    showTask(f.task);
  }
}

// The telemetry stream, read with fetch (EventSource cannot send the token, which
// read_requires_token needs); reconnects after 2 s.
async function streamTelemetry() {
  const badge = $("stream");
  for (;;) {
    try {
      const r = await fetch(`/telemetry?rate_hz=${TELEMETRY_HZ}`, { headers: headers(true) });
      if (!r.ok) throw new Error(`telemetry: ${r.status}`);
      badge.dataset.state = "live"; badge.textContent = `telemetry: ${TELEMETRY_HZ} Hz`;
      const reader = r.body.getReader();
      const decoder = new TextDecoder();
      let buf = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += decoder.decode(value, { stream: true });
        let cut;
        while ((cut = buf.indexOf("\n\n")) >= 0) {
          const event = buf.slice(0, cut);
          buf = buf.slice(cut + 2);
          const data = event.split("\n").filter((l) => l.startsWith("data:")).map((l) => l.slice(5)).join("\n");
          if (data) showTelemetry(JSON.parse(data));
        }
      }
    } catch (e) { /* shown by the badge; retried */ }
    badge.dataset.state = "retrying"; badge.textContent = "telemetry: reconnecting";
    await new Promise((ok) => setTimeout(ok, 2000));
  }
}

async function refreshHealth() {
  const h = $("health");
  try {
    const r = await fetch("/health");
    const d = await r.json();
    h.dataset.status = d.status; h.textContent = d.status;
    if (d.estop) showEstop(d.estop.latched, d.estop.reason);
    if (d.active_task) currentTask = d.active_task.id;
  } catch (e) { h.dataset.status = "unreachable"; h.textContent = "service unreachable"; }
}

async function refreshTasks() {
  try {
    const d = await api("GET", "/tasks?limit=20");
    const rows = d.tasks.map((t) => {
      const started = t.started_at ? new Date(t.started_at * 1000).toLocaleTimeString() : "–";
      const links = [`<a href="/tasks/${t.id}">record</a>`];
      if (t.recording_url && !["queued", "running"].includes(t.status)) {
        links.push(`<a class="recording" href="${t.recording_url}" download>recording.mcap</a>`);
      }
      return `<tr data-id="${t.id}"><td>${t.id}</td><td class="status-${t.status}">${t.status}</td>` +
        `<td>${t.phase || "–"}</td><td>${t.door_angle_deg === null ? "–" : fmt(t.door_angle_deg, 1)}</td>` +
        `<td>${started}</td><td>${links.join(" · ")}</td></tr>`;
    });
    $("task-list").tBodies[0].innerHTML = rows.join("") || `<tr><td colspan="6">no task yet</td></tr>`;
    // The shown task once it has ended (telemetry carries only the running one).
    const shown = d.tasks.find((t) => t.id === currentTask);
    if (shown && !["queued", "running"].includes(shown.status)) showTask(shown);
    else if (shown) showEstimate(shown.estimate);       // the running task's estimate, once it has one
  } catch (e) { say(e.message); }
}

showToken();
refreshHealth();
refreshTasks();
streamTelemetry();
setInterval(refreshHealth, 2000);
setInterval(refreshTasks, 2000);
