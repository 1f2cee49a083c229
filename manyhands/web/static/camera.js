// The camera page: streams the camera to the manyhands console as JPEG frames over a websocket.
// Wire format: see manyhands/web/protocol.py (20-byte header, then the JPEG).

const $ = (id) => document.getElementById(id);
const video = $("video");
// An OffscreenCanvas encodes without touching the page's layout; a plain canvas where there is none.
const canvas = "OffscreenCanvas" in window ? new OffscreenCanvas(640, 480) : document.createElement("canvas");
const ctx = canvas.getContext("2d");
const MAX_BUFFERED = 512 * 1024; // bytes queued on the socket before frames are skipped
const JPEG_QUALITY = 0.8;

const stats = { state: "starting", sent: 0, acked: 0, skipped: 0, rttMs: null, latencyMs: null, offsetMs: 0 };
window.cameraStats = stats; // read by the tests

let ws = null;
let seq = 0;
let encoding = false;
let facing = "environment";
const sentAt = new Map(); // seq -> page-clock ms when captured
const sendTimes = [];
let clock = { offset: 0, bestRtt: Infinity, samples: [] };

const nowMs = () => performance.timeOrigin + performance.now();

function setState(text, kind) {
  stats.state = text;
  const el = $("state");
  el.textContent = text;
  el.className = "pill " + kind;
}

function message(text) { $("message").textContent = text || ""; }

async function startCamera() {
  if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    setState("no camera", "bad");
    message("This browser gives the camera only to https pages or localhost: open the https address " +
            "`manyhands serve` printed and accept its certificate.");
    return false;
  }
  if (video.srcObject) video.srcObject.getTracks().forEach((t) => t.stop());
  try {
    video.srcObject = await navigator.mediaDevices.getUserMedia({
      audio: false,
      video: { width: { ideal: 640 }, height: { ideal: 480 }, frameRate: { ideal: 30 }, facingMode: { ideal: facing } },
    });
  } catch (err) {
    setState("no camera", "bad");
    message(`The camera was not granted: ${err.name}. Allow it in the browser's site settings and reload.`);
    return false;
  }
  await video.play();
  $("size").textContent = `${video.videoWidth}x${video.videoHeight}`;
  return true;
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  setState("connecting", "wait");
  ws = new WebSocket(`${scheme}://${location.host}/ws/camera${location.search}`);
  ws.binaryType = "arraybuffer";
  let busy = false;
  ws.onopen = () => { setState("connected", "ok"); message(""); ping(); };
  ws.onmessage = (event) => {
    if (typeof event.data !== "string") return;
    const msg = JSON.parse(event.data);
    if (msg.type === "busy") { busy = true; setState("busy", "bad"); message(msg.message); }
    else if (msg.type === "pong") onPong(msg);
    else if (msg.type === "ack") onAck(msg);
  };
  ws.onclose = () => {
    if (!busy) { setState("disconnected", "bad"); message("Lost the console; reconnecting..."); }
    ws = null;
    setTimeout(connect, busy ? 5000 : 1000);
  };
}

function ping() {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "ping", t: nowMs() }));
}

function onPong(msg) {
  // NTP-style: the server's clock at the middle of the round trip; keep the tightest recent sample.
  const t1 = nowMs();
  const rtt = t1 - msg.t;
  clock.samples.push({ rtt, offset: msg.server - (msg.t + t1) / 2 });
  if (clock.samples.length > 10) clock.samples.shift();
  const best = clock.samples.reduce((a, b) => (b.rtt < a.rtt ? b : a));
  clock.offset = best.offset;
  stats.offsetMs = clock.offset;
}

function onAck(msg) {
  const t0 = sentAt.get(msg.seq);
  if (t0 === undefined) return;
  for (const k of sentAt.keys()) { if (k <= msg.seq) sentAt.delete(k); else break; }
  stats.acked += 1;
  stats.rttMs = nowMs() - t0;
  stats.latencyMs = msg.latency_ms;
}

function ready() {
  return ws && ws.readyState === WebSocket.OPEN && !encoding && ws.bufferedAmount <= MAX_BUFFERED;
}

async function sendEncoded(source, w, h, captureMs) {
  // One frame in flight at a time: encoding is the page's main cost.
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; $("size").textContent = `${w}x${h}`; }
  encoding = true;
  const n = ++seq;
  try {
    ctx.drawImage(source, 0, 0, w, h);
    const blob = canvas.convertToBlob
      ? await canvas.convertToBlob({ type: "image/jpeg", quality: JPEG_QUALITY })
      : await new Promise((done) => canvas.toBlob(done, "image/jpeg", JPEG_QUALITY));
    if (!blob || !ws || ws.readyState !== WebSocket.OPEN) return;
    const jpeg = new Uint8Array(await blob.arrayBuffer());
    const out = new Uint8Array(20 + jpeg.length);
    const view = new DataView(out.buffer);
    out.set([0x4d, 0x48, 0x46, 0x31], 0); // "MHF1"
    view.setUint32(4, n >>> 0, true);
    view.setFloat64(8, captureMs + clock.offset, true); // on the server's clock
    view.setUint16(16, w, true);
    view.setUint16(18, h, true);
    out.set(jpeg, 20);
    ws.send(out);
    sentAt.set(n, captureMs);
    stats.sent += 1;
    sendTimes.push(performance.now());
  } finally {
    encoding = false;
  }
}

async function trackLoop(track) {
  // Frames straight from the camera track (Chrome): no wait for the video element to present them.
  // A frame is read the moment the capturer delivers it, so the read time is its capture time.
  stats.grab = "track";
  const reader = new MediaStreamTrackProcessor({ track, maxBufferSize: 1 }).readable.getReader();
  while (true) {
    const { value: frame, done } = await reader.read();
    if (done) return;
    const captureMs = nowMs();
    if (ready()) {
      sendEncoded(frame, frame.displayWidth, frame.displayHeight, captureMs).finally(() => frame.close());
    } else {
      stats.skipped += 1;
      frame.close();
    }
  }
}

function videoLoop() {
  // Elsewhere: each frame the video element presents, stamped with its capture time where the browser gives it.
  stats.grab = "video";
  if ("requestVideoFrameCallback" in HTMLVideoElement.prototype) {
    const onFrame = (now, meta) => {
      const t = meta && meta.captureTime ? Math.min(meta.captureTime, now) : now;
      if (ready()) sendEncoded(video, video.videoWidth, video.videoHeight, performance.timeOrigin + t);
      else stats.skipped += 1;
      video.requestVideoFrameCallback(onFrame);
    };
    video.requestVideoFrameCallback(onFrame);
  } else {
    setInterval(() => {
      if (ready() && video.videoWidth) sendEncoded(video, video.videoWidth, video.videoHeight, nowMs());
    }, 1000 / 30);
  }
}

let grabbed = null; // the track clone trackLoop reads; stopped when the camera is switched
let videoLooping = false;
function frameLoop() {
  const track = video.srcObject && video.srcObject.getVideoTracks()[0];
  const wanted = new URLSearchParams(location.search).get("grab");
  if (grabbed) { grabbed.stop(); grabbed = null; }
  if (track && "MediaStreamTrackProcessor" in window && wanted !== "video") {
    grabbed = track.clone();
    trackLoop(grabbed);
  } else if (!videoLooping) {
    videoLooping = true; // the video element's callbacks follow whatever stream it plays
    videoLoop();
  }
}

setInterval(() => {
  const now = performance.now();
  while (sendTimes.length && now - sendTimes[0] > 1000) sendTimes.shift();
  $("fps").textContent = sendTimes.length.toFixed(1);
  $("rtt").textContent = stats.rttMs === null ? "-" : stats.rttMs.toFixed(0);
  $("latency").textContent = stats.latencyMs === null || stats.latencyMs === undefined ? "-" : stats.latencyMs.toFixed(0);
  if (ws && ws.readyState === WebSocket.OPEN && stats.rttMs !== null) ws.send(JSON.stringify({ type: "rtt", ms: stats.rttMs, sent: stats.sent, skipped: stats.skipped, grab: stats.grab }));
  ping();
}, 1000);

$("switch").onclick = async () => {
  facing = facing === "environment" ? "user" : "environment";
  if (await startCamera()) frameLoop();
};
$("mirror").onclick = () => {
  const m = getComputedStyle(video).getPropertyValue("--mirror").trim() === "-1" ? "1" : "-1";
  video.style.setProperty("--mirror", m); // the preview only: frames are always sent as the camera sees them
};

(async () => {
  if (await startCamera()) { connect(); frameLoop(); }
})();
