// The study page: instructions and consent, then each part of the study (play, judge) as a
// thin screen of a session that runs on the server. The page sends key presses and releases
// and answers pings; it draws the frames and texts the server sends. It decides nothing.
"use strict";

// The keys the server accepts (its ALLOWED_CODES, sent with the study); others stay the page's.
let CODES = new Set();

const $ = (id) => document.getElementById(id);
const show = (id) => { for (const s of ["intro", "message", "game"]) $(s).hidden = s !== id; };

function message(title, text) {
  $("message-title").textContent = title;
  $("message-text").textContent = text;
  show("message");
}

async function start() {
  let study;
  try {
    study = await (await fetch("api/study")).json();
  } catch (e) {
    return message("The study cannot be reached", "Please try again in a few minutes.");
  }
  CODES = new Set(study.keys);
  document.title = study.title;
  $("title").textContent = study.title;
  $("instructions").textContent = study.instructions;
  let participant = new URLSearchParams(location.search).get("participant");
  if (study.participant === "link" && !participant) {
    return message("This link has no participant id", "Please open the link you were given.");
  }
  if (study.participant !== "link") participant = null;  // typed in the game's name screen
  const agree = $("agree");
  if (study.consent) {
    $("consent").textContent = study.consent;
    $("consent-box").hidden = false;
    agree.addEventListener("change", () => { $("begin").disabled = !agree.checked; });
  } else {
    $("begin").disabled = false;
  }
  show("intro");
  $("begin").addEventListener("click", async () => {
    $("begin").disabled = true;
    // Each part's last message says what the server did: "saved" only once the file is in
    // place, "failed" with the one sentence to show, "nothing" when nothing was recorded.
    let saved = false;
    for (const part of study.parts) {
      const ended = await runPart(part, participant);
      if (!ended) return;
      participant = ended.participant || participant;
      if (ended.outcome === "saved") saved = true;
      if (ended.outcome === "failed") return message("Not saved", ended.text);
      if (ended.stopping) {
        return message("The study has stopped", saved
          ? "The study server was stopped; what you did is saved. You can close this page now."
          : "The study server was stopped before anything was recorded. You can close this page now.");
      }
    }
    message("Thank you", saved
      ? "Everything is saved. You can close this page now."
      : "Nothing was recorded. You can close this page now.");
  }, { once: true });
}

async function runPart(part, participant) {
  const reply = await fetch("api/session", {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ part, participant }),
  });
  const body = await reply.json().catch(() => ({}));
  if (!reply.ok) {
    message("The session could not start", body.error || `The server said ${reply.status}.`);
    return null;
  }
  const url = new URL("ws/" + body.token, location.href);
  url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  show("game");
  return new Promise((resolve) => playOver(new WebSocket(url), resolve));
}

function playOver(ws, resolve) {
  ws.binaryType = "arraybuffer";
  const ctx = $("canvas").getContext("2d");
  const image = ctx.createImageData(160, 210);
  const palette = new Uint8Array(256 * 3);
  let decoding = Promise.resolve();
  let ended = null;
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
    $("panel-lines").replaceChildren(...m.panel.map(([text, size, colour]) => {
      const div = document.createElement("div");
      div.className = "c-" + colour;
      if (text) {
        div.textContent = text;
        div.style.fontSize = Math.round(size * 0.68) + "px";
      } else {
        div.style.height = Math.round(size / 2) + "px";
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
    if (m.t === "ping") send({ t: "pong", id: m.id });
    else if (m.t === "screen") screen(m);
    else if (m.t === "palette") for (const [v, r, g, b] of m.entries) palette.set([r, g, b], v * 3);
    else if (m.t === "end") ended = m;
    else if (m.t === "error") message("The session could not start", m.text);
  });
  ws.addEventListener("close", (e) => {
    window.removeEventListener("keydown", keydown);
    window.removeEventListener("keyup", keyup);
    window.removeEventListener("blur", blur);
    if (ended) return resolve(ended);
    if ($("message").hidden) {
      message("The session ended", e.reason || "The connection to the study server was lost; what you played until then is kept on the server.");
    }
    resolve(null);
  });
}

start();
