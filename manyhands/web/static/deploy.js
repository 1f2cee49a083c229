// The deploy page: the STOP button (and Space / Escape) send {"type": "estop"}; the deploy's state is shown as
// it comes. A page that is not connected says so loudly: its button cannot stop anything then.
const $ = (id) => document.getElementById(id);
const stats = { states: 0, estopsSent: 0, lastState: null, stopped: null, connected: false };
window.deployStats = stats; // read by the tests
let ws = null;

function banner(text, kind) { const b = $("banner"); b.textContent = text; b.className = kind; }

function sendStop() {
  if (!ws || ws.readyState !== WebSocket.OPEN) {
    banner("NOT CONNECTED: this page cannot stop the robot. Press Space in the deploy's terminal or Ctrl-C.", "bad");
    return;
  }
  ws.send(JSON.stringify({ type: "estop" }));
  stats.estopsSent += 1;
  banner("stop sent...", "bad");
}

$("stop").addEventListener("click", sendStop);
document.addEventListener("keydown", (e) => {
  if (e.key === " " || e.key === "Escape") { e.preventDefault(); sendStop(); }
});

function show(state) {
  stats.states += 1;
  stats.lastState = state;
  $("phase").textContent = state.phase || "-";
  $("robot").textContent = state.robot || "-";
  $("task").textContent = state.task ? `${state.task} / ${state.object || ""}` : "-";
  $("episode").textContent = state.episode != null ? `${state.episode + 1} of ${state.episodes}` : "-";
  $("step").textContent = state.step != null ? `${state.step} of ${state.steps}` : "-";
  $("elapsed").textContent = state.elapsed_s != null ? `${state.elapsed_s.toFixed(1)} s` : "-";
  $("slow").textContent = state.slow == null ? "-" : (state.slow ? "on" : "off");
  const counts = Object.entries(state.event_counts || {}).map(([k, n]) => `${k} ${n}`);
  $("counts").textContent = counts.length ? counts.join(", ") : "none";
  const list = $("events");
  list.replaceChildren(...(state.last_events || []).map((e) => {
    const li = document.createElement("li");
    const kind = document.createElement("b");
    kind.textContent = e.kind;
    li.append(kind, ` ${e.detail}`);
    return li;
  }));
  const reason = state.stopped || state.stopped_by_page;
  if (reason) stopped(reason);
  else if (stats.connected) banner(state.phase === "done" ? "deploy finished" : "running: STOP is armed", "ok");
}

function stopped(reason) {
  stats.stopped = reason;
  banner(`STOPPED: ${reason}`, "bad");
  $("stop").disabled = true;
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${scheme}://${location.host}/ws/deploy${location.search}`);
  ws.onopen = () => {
    stats.connected = true;
    $("link").textContent = "connected"; $("link").className = "pill ok";
    if (!stats.stopped) { $("stop").disabled = false; banner("connected: STOP is armed", "ok"); }
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    if (msg.type === "state") show(msg);
    else if (msg.type === "estop") stopped(msg.reason);
    else if (msg.type === "busy") banner(msg.message, "bad");
  };
  ws.onclose = () => {
    stats.connected = false;
    $("link").textContent = "disconnected"; $("link").className = "pill bad";
    if (!stats.stopped) {
      $("stop").disabled = false; // a click says loudly that it cannot stop anything
      banner("NOT CONNECTED: this page cannot stop the robot. Press Space in the deploy's terminal or Ctrl-C.", "bad");
    }
    setTimeout(connect, 1000);
  };
}
connect();
