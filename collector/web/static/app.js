// The study page: instructions and consent, then each part of the study (play, judge) as a
// thin screen of a session that runs on the server, then one final screen (with the study's
// completion code or link back to a crowd-work site). The page sends key presses and releases
// and answers pings; it draws the frames and texts the server sends. It decides nothing: the
// server counts a participant's games (a reload or a return resumes them).
"use strict";

// The keys the server accepts (its ALLOWED_CODES, sent with the study); others stay the page's.
let CODES = new Set();
let study = null;
// The server pings every 0.5 s: this long without a ping, the page says the connection is
// lost (and goes back to the game if the pings come back); after GIVE_UP_MS it stops.
const SILENT_MS = 1500;
const GIVE_UP_MS = 20000;
// Leaving while a part runs asks first (a game in progress would end).
let guardLeaving = false;
window.addEventListener("beforeunload", (e) => {
  if (!guardLeaving) return;
  e.preventDefault();
  e.returnValue = "";  // older browsers need a value to ask
});

const $ = (id) => document.getElementById(id);
const show = (id) => {
  for (const s of ["intro", "message", "game", "between"]) $(s).hidden = s !== id;
  document.body.dataset.screen = id;  // for the page's tests
};

function message(title, text) {
  $("message-title").textContent = title;
  $("message-text").textContent = text;
  $("completion").hidden = true;
  show("message");
}

// Every request about a participant names them (?participant=ID), so that a proxy in front of
// several study servers (docs/online-studies.md: nginx's hash $arg_participant) sends all of a
// participant's requests, websocket included, to the one server holding their files; a page
// whose id is typed in the game names a key of its own (?route=) until then.
const pageRoute = Math.random().toString(36).slice(2, 12);
function routed(path, participant) {
  const key = participant ? "participant=" + encodeURIComponent(participant) : "route=" + pageRoute;
  return path + (path.includes("?") ? "&" : "?") + key;
}

// A server refuses more than a few requests from one address at once (429): a crowd behind one
// proxy may meet that, so the page waits a moment and asks again (for up to half a minute).
async function getJSON(url, options) {
  for (let tries = 0; ; tries++) {
    const reply = await fetch(url, options);
    const body = await reply.json().catch(() => ({}));
    if (reply.status !== 429 || tries >= 20) return { ok: reply.ok, status: reply.status, body };
    await new Promise((r) => setTimeout(r, 500 + 1500 * Math.random()));
  }
}

// An id typed in the game's name screen: the page goes on under ?participant=ID (so that a
// reload keeps it, and a proxy sends the rest to the id's own server).
function moveTo(participant) {
  const address = new URL(location.href);
  address.searchParams.set("participant", participant);
  history.replaceState(null, "", address);
}

async function start() {
  try {
    study = (await getJSON("api/study")).body;
    if (!study.parts) throw new Error("no study");
  } catch (e) {
    return message("The study cannot be reached", "Please try again in a few minutes.");
  }
  CODES = new Set(study.keys);
  document.title = study.title;
  $("title").textContent = study.title;
  $("instructions").textContent = study.instructions;
  let participant = null;  // "ask": typed in the game's name screen
  let budget = null;
  const linked = new URLSearchParams(location.search).get("participant");
  // "ask": an id typed before is in the address (moveTo), so a reload goes on with it.
  if (study.participant === "link" || linked) {
    participant = linked;
    if (!participant) {
      return message("This link has no participant id", "Please open the link you were given.");
    }
    let reply;
    try {
      reply = await getJSON(routed("api/participant?id=" + encodeURIComponent(participant), participant));
    } catch (e) {
      return message("The study cannot be reached", "Please try again in a few minutes.");
    }
    if (!reply.ok) return message("This link cannot be used", reply.body.error || "Please open the link you were given.");
    budget = reply.body;
    participant = budget.participant;
    if (study.games && budget.games_played > 0 && study.parts.includes("play")) {
      $("resume").textContent = budget.games_left > 0
        ? `Welcome back: you have played ${budget.games_played} of your ${study.games} games; the rest go on from here.`
        : `Welcome back: you have played all ${study.games} of your games.`;
      $("resume").hidden = false;
    }
  }
  const agree = $("agree");
  if (study.consent) {
    $("consent").textContent = study.consent;
    $("consent-box").hidden = false;
    agree.addEventListener("change", () => { $("begin").disabled = !agree.checked; });
  } else {
    $("begin").disabled = false;
  }
  show("intro");
  $("begin").addEventListener("click", () => {
    $("begin").disabled = true;
    runStudy(participant, budget);
  }, { once: true });
}

async function runStudy(participant, budget) {
  // Each part's last message says what the server did: "saved" only once the file is in
  // place, "failed" with the one sentence to show, "nothing" when nothing was recorded.
  let saved = false;
  const played = budget ? budget.games_played : 0;
  const parts = study.parts.filter((p) => !(p === "play" && budget && budget.games_left === 0));
  for (const [i, part] of parts.entries()) {
    if (i > 0 && part === "judge") await between();
    let ended = await runPart(part, participant);
    if (ended && ended.outcome === "identified") {  // the id typed: on under it (moveTo)
      participant = ended.participant;
      moveTo(participant);
      ended = await runPart(part, participant);
    }
    if (!ended) return;  // the page says why already
    participant = ended.participant || participant;
    if (ended.outcome === "saved") saved = true;
    if (ended.outcome === "failed") return message("Not saved", ended.text);
    if (ended.stopping) {
      return message("The study has stopped", saved
        ? "The study server was stopped; what you did is saved. You can close this page now."
        : "The study server was stopped before anything was recorded. You can close this page now.");
    }
  }
  let returning = played > 0;
  if (!saved && !returning && participant && study.games) {  // an id typed: ask its games
    const reply = await getJSON(routed("api/participant?id=" + encodeURIComponent(participant), participant)).catch(() => null);
    returning = Boolean(reply && reply.ok && reply.body.games_played > 0);
  }
  finish(saved, returning);
}

// The play part is over and judging comes next: one screen says so, and waits for the person.
function between() {
  $("between-text").textContent =
    `Now you will watch ${study.clips} short clips of Space Invaders. For each, say whether a ` +
    "person or a computer program played it (H or A), then how sure you are (1, 2 or 3).";
  show("between");
  $("go-on").disabled = false;
  return new Promise((resolve) => {
    $("go-on").addEventListener("click", () => { $("go-on").disabled = true; resolve(); }, { once: true });
  });
}

// The one final screen: thanks, what is saved, and the study's completion code and link.
function finish(saved, returning) {
  const { code, url } = study.completion || {};
  let text = saved ? "Everything you did is saved."
    : returning ? "Your earlier games are kept; nothing new was recorded this time."
      : "Nothing was recorded.";
  if (!url) text += " You can close this page now.";
  message("Thank you", text);
  $("completion-code-box").hidden = !code;
  $("completion-code").textContent = code || "";
  $("completion-link").hidden = !url;
  if (url) $("completion-link").href = url;
  $("completion").hidden = !(code || url);
  document.body.dataset.state = "finished";
}

async function runPart(part, participant) {
  let reply;
  try {
    reply = await getJSON(routed("api/session", participant), {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ part, participant }),
    });
  } catch (e) {
    message("The study server cannot be reached", "It may have stopped; please try again in a few minutes.");
    return null;
  }
  if (!reply.ok) {
    message("The session could not start", reply.body.error || `The server said ${reply.status}.`);
    return null;
  }
  const url = new URL(routed("ws/" + reply.body.token, participant), location.href);
  url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  $("hint").hidden = part !== "play";  // the keys matter only in a game
  $("overlay").hidden = true;
  $("panel-lines").replaceChildren();
  show("game");
  guardLeaving = true;
  const ended = await new Promise((resolve) => playOver(new WebSocket(url), resolve));
  guardLeaving = false;
  return ended;
}

function playOver(ws, resolve) {
  ws.binaryType = "arraybuffer";
  const ctx = $("canvas").getContext("2d");
  const image = ctx.createImageData(160, 210);
  const palette = new Uint8Array(256 * 3);
  let decoding = Promise.resolve();
  let ended = null;
  let told = false;  // the page shows the server's word (an error, the study stopping)
  let lost = false;  // "connection lost" shown while the server is silent
  let lastHeard = performance.now();
  const held = new Set();

  const send = (msg) => { if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg)); };
  const onKey = (down) => (e) => {
    if (!CODES.has(e.code)) return;
    e.preventDefault();  // no scrolling by Space or the arrows
    if (down && e.repeat) return;  // a held key is one press, as in the window
    if (down) held.add(e.code); else held.delete(e.code);
    send({ t: "key", code: e.code, down, char: down && e.key.length === 1 ? e.key : "" });
  };
  const keydown = onKey(true), keyup = onKey(false);
  const blur = () => {  // keys released while the page was not in front
    for (const code of held) send({ t: "key", code, down: false, char: "" });
    held.clear();
  };
  window.addEventListener("keydown", keydown);
  window.addEventListener("keyup", keyup);
  window.addEventListener("blur", blur);

  const watchdog = setInterval(() => {
    const silent = performance.now() - lastHeard;
    if (silent > GIVE_UP_MS) {
      ws.close();
    } else if (silent > SILENT_MS && !lost && !told) {
      lost = true;
      message("Connection lost", "The study server has not answered for a few seconds; " +
        "waiting for it. What you played until now is kept on the server.");
    }
  }, 250);

  const draw = async (data) => {
    const kind = new Uint8Array(data, 0, 1)[0];
    const px = image.data;
    if (kind === 0) {
      for (let i = 0; i < px.length; i += 4) { px[i] = 12; px[i + 1] = 12; px[i + 2] = 20; px[i + 3] = 255; }
    } else {
      const stream = new Blob([data.slice(1)]).stream().pipeThrough(new DecompressionStream("deflate"));
      const bytes = new Uint8Array(await new Response(stream).arrayBuffer());
      if (kind === 1) {
        for (let p = 0, i = 0; p < bytes.length; p++, i += 4) {
          const c = bytes[p] * 3;
          px[i] = palette[c]; px[i + 1] = palette[c + 1]; px[i + 2] = palette[c + 2]; px[i + 3] = 255;
        }
      } else {
        for (let p = 0, i = 0; p < bytes.length; p += 3, i += 4) {
          px[i] = bytes[p]; px[i + 1] = bytes[p + 1]; px[i + 2] = bytes[p + 2]; px[i + 3] = 255;
        }
      }
    }
    ctx.putImageData(image, 0, 0);
  };

  const screen = (m) => {
    const box = $("overlay");
    box.hidden = !m.overlay;
    if (m.overlay) {
      const [title, lines, warn] = m.overlay;
      $("overlay-title").textContent = title;
      box.classList.toggle("warn", warn);
      $("overlay-lines").replaceChildren(...lines.map((text) => {
        const div = document.createElement("div");
        div.textContent = text;
        return div;
      }));
    }
    // Sizes are the window's pixels at full size; the page scales them with the game (--h).
    $("panel-lines").replaceChildren(...m.panel.map(([text, size, colour]) => {
      const div = document.createElement("div");
      div.className = "c-" + colour;
      if (text) {
        div.textContent = text;
        div.style.fontSize = `calc(var(--h) * ${(size * 0.68 / 630).toFixed(5)})`;
      } else {
        div.style.height = `calc(var(--h) * ${(size / 2 / 630).toFixed(5)})`;
      }
      return div;
    }));
    $("dot").hidden = !m.rec;
    document.body.dataset.state = m.state;  // for the page's tests
  };

  ws.addEventListener("message", (e) => {
    if (typeof e.data !== "string") {
      const data = e.data;
      decoding = decoding.then(() => draw(data));  // in order
      return;
    }
    const m = JSON.parse(e.data);
    if (m.t === "ping") {
      // Only the pings say the server's front is alive: a game's frames and texts come from
      // the process that plays it, which goes on while the front is stopped or starved.
      lastHeard = performance.now();
      if (lost && !told) {  // the server is back
        lost = false;
        show("game");
      }
      send({ t: "pong", id: m.id });
    }
    else if (m.t === "screen") screen(m);
    else if (m.t === "palette") for (const [v, r, g, b] of m.entries) palette.set([r, g, b], v * 3);
    else if (m.t === "end") ended = m;
    else if (m.t === "stopping") {
      told = true;
      message("The study has stopped", "The study server is stopping; what you did until now is being saved.");
    } else if (m.t === "error") {
      told = true;
      message("The session could not start", m.text);
    }
  });
  ws.addEventListener("close", (e) => {
    clearInterval(watchdog);
    window.removeEventListener("keydown", keydown);
    window.removeEventListener("keyup", keyup);
    window.removeEventListener("blur", blur);
    if (ended) return resolve(ended);
    if (!told) {
      if (e.code === 1001) {
        message("The study has stopped", "The study server was stopped. What you played until then is kept on the server.");
      } else if (e.reason) {
        message("The session ended", e.reason);
      } else {
        message("Connection lost", "The connection to the study server was lost. What you " +
          "played until then is kept on the server; please tell the researchers.");
      }
    }
    document.body.dataset.state = "closed";
    resolve(null);
  });
}

start();
