// The CollabVLA operator console (served by collabvla.serving.console_http; no build step).
// Every text from the server (questions, reflections, answers) is set with textContent: never as markup.
"use strict";

const POLL_MS = 400;
const DRAG_PIXELS = 6; // a press that moves less than this (on screen) is a click: a point cue
const token = new URLSearchParams(window.location.search).get("token");
const cards = new Map(); // session id -> {root, els, cue, drag, frameVersion, frameSize, questionId}

function withToken(url) {
  return token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : url;
}

function headers(extra) {
  const h = Object.assign({}, extra || {});
  if (token) h["Authorization"] = "Api-Key " + token;
  return h;
}

function setText(el, text) {
  el.textContent = text == null ? "" : String(text);
}

function imagePoint(card, event) {
  // the pointer position in pixels of the frame itself (the <img> is shown enlarged)
  const img = card.els.frame;
  const rect = img.getBoundingClientRect();
  const [w, h] = card.frameSize || [img.naturalWidth, img.naturalHeight];
  const x = Math.min(Math.max(event.clientX - rect.left, 0), rect.width - 0.001);
  const y = Math.min(Math.max(event.clientY - rect.top, 0), rect.height - 0.001);
  return { x: (x * w) / rect.width, y: (y * h) / rect.height, sx: x, sy: y };
}

function showCue(card) {
  const { point, box } = card.els;
  const cue = card.cue;
  point.classList.add("hidden");
  box.classList.add("hidden");
  if (!cue) {
    setText(card.els.cue, "No mark: click the frame for a point, drag for a box.");
    return;
  }
  const img = card.els.frame.getBoundingClientRect();
  const [w, h] = card.frameSize;
  const sx = img.width / w;
  const sy = img.height / h;
  if (cue.point) {
    point.style.left = cue.point[0] * sx + "px";
    point.style.top = cue.point[1] * sy + "px";
    point.classList.remove("hidden");
    setText(card.els.cue, "Point at (" + cue.point.map((v) => v.toFixed(1)).join(", ") + ")");
  } else {
    const [x0, y0, x1, y1] = cue.box;
    box.style.left = x0 * sx + "px";
    box.style.top = y0 * sy + "px";
    box.style.width = (x1 - x0) * sx + "px";
    box.style.height = (y1 - y0) * sy + "px";
    box.classList.remove("hidden");
    setText(card.els.cue, "Box (" + cue.box.map((v) => v.toFixed(1)).join(", ") + ")");
  }
}

function makeCard(id) {
  const root = document.getElementById("session-template").content.firstElementChild.cloneNode(true);
  const q = (sel) => root.querySelector(sel);
  const els = {
    label: q(".label"), state: q(".state"), instruction: q(".instruction"), frame: q(".frame"),
    wrap: q(".frame-wrap"), point: q(".mark.point"), box: q(".mark.box"), meta: q(".meta"),
    question: q(".question"), questionText: q(".question-text"), remaining: q(".remaining"),
    form: q(".reply"), tip: q(".tip"), send: q(".send"), clear: q(".clear"), cue: q(".cue"),
    feedback: q(".feedback"), reflections: q(".reflections"), dialogue: q(".dialogue tbody"),
    download: q(".download"),
  };
  root.dataset.session = id;
  const card = { root, els, cue: null, drag: null, frameVersion: -1, frameSize: null, questionId: null };
  els.download.href = withToken("/api/sessions/" + encodeURIComponent(id) + "/dialogue.zip");
  els.wrap.addEventListener("mousedown", (e) => {
    if (!card.frameSize) return;
    e.preventDefault();
    card.drag = imagePoint(card, e);
  });
  window.addEventListener("mouseup", (e) => {
    if (!card.drag) return;
    const a = card.drag;
    const b = imagePoint(card, e);
    card.drag = null;
    if (Math.hypot(b.sx - a.sx, b.sy - a.sy) < DRAG_PIXELS) {
      card.cue = { point: [a.x, a.y] };
    } else {
      card.cue = { box: [Math.min(a.x, b.x), Math.min(a.y, b.y), Math.max(a.x, b.x), Math.max(a.y, b.y)] };
    }
    showCue(card);
  });
  els.clear.addEventListener("click", () => {
    card.cue = null;
    showCue(card);
  });
  els.form.addEventListener("submit", (e) => {
    e.preventDefault();
    send(id, card);
  });
  showCue(card);
  return card;
}

async function send(id, card) {
  const body = { text: card.els.tip.value, question: card.questionId };
  if (card.cue && card.cue.point) body.point = card.cue.point;
  if (card.cue && card.cue.box) body.box = card.cue.box;
  try {
    const res = await fetch("/api/sessions/" + encodeURIComponent(id) + "/answer", {
      method: "POST",
      headers: headers({ "Content-Type": "application/json" }),
      body: JSON.stringify(body),
    });
    const reply = await res.json();
    if (!res.ok) {
      setText(card.els.feedback, "Not sent: " + reply.error);
      return;
    }
    setText(card.els.feedback, reply.delivered === "answer" ? "Answer delivered." : "Tip queued for the next step.");
    card.els.tip.value = "";
    card.cue = null;
    showCue(card);
  } catch (err) {
    setText(card.els.feedback, "Not sent: " + err);
  }
}

function render(s) {
  let card = cards.get(s.id);
  if (!card) {
    card = makeCard(s.id);
    cards.set(s.id, card);
    document.getElementById("sessions").prepend(card.root);
  }
  const els = card.els;
  setText(els.label, s.label);
  setText(els.state, s.connected ? "episode " + s.episode + ", step " + s.step : "(disconnected)");
  setText(els.instruction, s.instruction ? "Task: " + s.instruction : "");
  if (s.frame_version !== card.frameVersion && s.frame_size) {
    card.frameVersion = s.frame_version;
    card.frameSize = s.frame_size;
    els.frame.src = withToken("/api/sessions/" + encodeURIComponent(s.id) + "/frame.png?v=" + s.frame_version);
  }
  setText(els.meta, "p(ask) " + s.ask_probability.toFixed(2) + (s.tips_waiting ? ", tips waiting: " + s.tips_waiting : ""));
  const q = s.question;
  card.questionId = q ? q.id : null;
  els.question.classList.toggle("hidden", !q);
  if (q) {
    setText(els.questionText, q.text);
    setText(els.remaining, "(" + Math.ceil(q.remaining_s) + " s left)");
  }
  els.send.disabled = !s.connected || (!q && !s.takes_tips);
  els.send.textContent = q ? "Send answer" : "Send tip";
  // reflections: newest first
  els.reflections.replaceChildren(
    ...s.reflections.slice().reverse().map((r) => {
      const li = document.createElement("li");
      li.value = r.step;
      li.className = r.asked ? "asked" : "";
      li.textContent = "p(ask) " + r.ask_probability.toFixed(2) + " · " + (r.asked ? "asked: " + r.question : r.reflection);
      return li;
    }),
  );
  els.dialogue.replaceChildren(
    ...s.dialogue.map((t) => {
      const tr = document.createElement("tr");
      let answer = t.answer || "";
      if (t.point) answer += " [point " + t.point.map((v) => v.toFixed(0)).join(", ") + "]";
      if (t.box) answer += " [box " + t.box.map((v) => v.toFixed(0)).join(", ") + "]";
      if (t.timed_out) answer = "(no answer: went on)";
      const latency = t.latency_s == null ? "" : t.latency_s.toFixed(1) + " s";
      for (const text of [t.step, t.kind, t.question || "", answer, latency]) {
        const td = document.createElement("td");
        td.textContent = String(text);
        tr.appendChild(td);
      }
      return tr;
    }),
  );
}

async function poll() {
  const status = document.getElementById("status");
  try {
    const res = await fetch("/api/state", { headers: headers(), cache: "no-store" });
    const state = await res.json();
    if (!res.ok) throw new Error(state.error || res.status);
    state.sessions.forEach(render);
    const live = state.sessions.filter((s) => s.connected).length;
    setText(status, live + " robot session(s) connected; unanswered questions time out after " + state.timeout_s + " s");
  } catch (err) {
    setText(status, "cannot reach the console: " + err.message);
  }
  window.setTimeout(poll, POLL_MS);
}

poll();
