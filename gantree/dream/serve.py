"""``gantree dream --serve``: a local web page where a person plays inside the model with the keyboard.

The page (served on 127.0.0.1 only) shows the current frame and sends the action of the keys held down
once per agent step (15 per second): arrow keys for UP, DOWN, LEFT and RIGHT, space for FIRE, combined
into the game's action of that name (UP + space is UPFIRE) or NOOP where the game has none. Key M
switches between the dream and the real emulator, both restarted from the same start (a real reset,
:func:`~gantree.dream.env.start_from_env`); key R restarts.

The server holds one session (one player); its HTTP API: ``GET /`` the page, ``POST /act?action=N`` one
agent step, ``POST /reset``, ``POST /world?name=dream|real``; each answers JSON with the frame as a PNG
data URL. ``/?keys=Right,Right,Space`` makes the page press those keys one agent step each instead of
reading the keyboard, and write what it did into ``<pre id="log">`` (the Chromium test drives it so).
"""

from __future__ import annotations

import base64
import io
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlparse

import numpy as np

from ..errors import UsageError
from .env import DreamEnv, as_rgb, context_frames, real_game, start_from_env


class PlaySession:
    """The dream and the real game of one player, from the same start; ``world`` says which the keys drive.
    ``actions``: the options of the real game's action set (:func:`~gantree.dream.env.real_game`)."""

    def __init__(self, model, game: str, seed: int = 0, scale: int = 4, actions: dict | None = None):
        self.model, self.seed, self.scale = model, seed, scale
        self.real = real_game(model, game, **(actions or {}))
        self.action_meanings = list(self.real.settings.action_meanings)
        self.world = "dream"
        self.lock = threading.Lock()  # one step at a time, whatever the browser sends
        self.reset()

    def reset(self) -> dict:
        """Both worlds back to the same start: a real reset with the seed, then the model's history."""
        self.real.reset(seed=self.seed)
        start = start_from_env(self.real, context_frames(self.model))
        self.start_state = self.real.clone_state()
        self.dream = DreamEnv(self.model, start=start, num_actions=len(self.action_meanings))
        self.dream.reset(seed=self.seed)
        self.agent_steps, self.score, self.done = 0, 0.0, False
        return self.state(None, 0.0)

    def switch(self, world: str) -> dict:
        if world not in ("dream", "real"):
            raise UsageError(f"world must be dream or real, got {world!r}")
        self.world = world
        return self.reset()

    def act(self, action: int) -> dict:
        """One agent step of the current world with ``action`` (a game over restarts it on the next step)."""
        if self.done:
            return self.reset()
        env = self.dream if self.world == "dream" else self.real
        _, reward, terminated, truncated, _ = env.step(action)
        self.agent_steps += 1
        self.score += reward
        self.done = terminated or truncated
        return self.state(action, reward)

    def state(self, action: int | None, reward: float) -> dict:
        from PIL import Image

        frame = (self.dream if self.world == "dream" else self.real).observation
        rgb = as_rgb(frame).repeat(self.scale, axis=0).repeat(self.scale, axis=1)
        buffer = io.BytesIO()
        Image.fromarray(rgb).save(buffer, "PNG")
        return {"world": self.world, "agent_steps": self.agent_steps, "action": action,
                "action_name": None if action is None else self.action_meanings[action], "reward": reward,
                "score": self.score, "done": self.done, "frame_sha": _digest(frame),
                "frame": "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()}


def _digest(frame: np.ndarray) -> str:
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(frame).data).hexdigest()[:12]


def make_server(session: PlaySession, port: int = 0) -> ThreadingHTTPServer:
    """An HTTP server on 127.0.0.1:``port`` (0: any free port) for ``session``; ``serve_forever()`` runs it."""

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args) -> None:  # one line per step would drown the terminal
            pass

        def reply(self, body: bytes, kind: str, code: int = 200) -> None:
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            if urlparse(self.path).path != "/":
                return self.reply(b"not found", "text/plain", 404)
            page = PAGE.replace("__ACTIONS__", json.dumps(session.action_meanings))
            self.reply(page.encode(), "text/html; charset=utf-8")

        def do_POST(self) -> None:
            url = urlparse(self.path)
            query = {key: values[0] for key, values in parse_qs(url.query).items()}
            try:
                with session.lock:
                    if url.path == "/act":
                        result = session.act(_action(query.get("action"), len(session.action_meanings)))
                    elif url.path == "/reset":
                        result = session.reset()
                    elif url.path == "/world":
                        result = session.switch(query.get("name", ""))
                    else:
                        return self.reply(b"not found", "text/plain", 404)
            except UsageError as error:
                return self.reply(json.dumps({"error": str(error)}).encode(), "application/json", 400)
            self.reply(json.dumps(result).encode(), "application/json")

    return ThreadingHTTPServer(("127.0.0.1", port), Handler)


def _action(text: str | None, count: int) -> int:
    try:
        action = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"action must be an integer in 0..{count - 1}, got {text!r}") from None
    if not 0 <= action < count:
        raise UsageError(f"action {action} is out of range 0..{count - 1}")
    return action


PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>gantree dream</title>
<style>body{background:#111;color:#ddd;font:14px sans-serif;margin:20px}img{image-rendering:pixelated;
border:3px solid #444}.real img{border-color:#3a7}.dream img{border-color:#a5f}</style></head>
<body class="dream"><h1>gantree dream</h1>
<p id="status">loading</p><img id="frame" alt="frame">
<p>Arrows: UP DOWN LEFT RIGHT; space: FIRE; M: dream / real emulator; R: restart.</p>
<pre id="log"></pre>
<script>
"use strict";
const ACTIONS = __ACTIONS__;
const KEYS = {ArrowUp: "UP", ArrowDown: "DOWN", ArrowLeft: "LEFT", ArrowRight: "RIGHT", " ": "FIRE"};
const held = new Set();
function actionOfHeld() {
  let name = ["UP", "DOWN"].filter(k => held.has(k)).join("") + ["RIGHT", "LEFT"].filter(k => held.has(k)).join("");
  if (held.has("FIRE")) name += "FIRE";
  const index = ACTIONS.indexOf(name || "NOOP");
  return index < 0 ? 0 : index;
}
async function post(path) {
  const state = await (await fetch(path, {method: "POST"})).json();
  document.getElementById("frame").src = state.frame;
  document.body.className = state.world;
  document.getElementById("status").textContent = state.world + " | agent step " + state.agent_steps +
    " | score " + state.score + (state.action_name ? " | " + state.action_name : "");
  return state;
}
document.addEventListener("keydown", event => {
  if (event.key === "m" || event.key === "M") { post("/world?name=" + (document.body.className === "dream" ? "real" : "dream")); return; }
  if (event.key === "r" || event.key === "R") { post("/reset"); return; }
  if (KEYS[event.key]) { held.add(KEYS[event.key]); event.preventDefault(); }
});
document.addEventListener("keyup", event => { if (KEYS[event.key]) held.delete(KEYS[event.key]); });
const press = key => document.dispatchEvent(new KeyboardEvent("keydown", {key}));
const release = key => document.dispatchEvent(new KeyboardEvent("keyup", {key}));
async function scripted(keys) {
  const log = [await post("/reset")];
  for (const key of keys) {
    if (key !== "none") press(key);
    log.push(await post("/act?action=" + actionOfHeld()));
    if (key !== "none") release(key);
  }
  document.getElementById("log").textContent = JSON.stringify(log.map(s => ({world: s.world, action: s.action,
    action_name: s.action_name, frame_sha: s.frame_sha, agent_steps: s.agent_steps})));
}
const keys = new URLSearchParams(location.search).get("keys");
if (keys !== null) {
  scripted(keys.split(",").map(k => k === "Space" ? " " : k.startsWith("Arrow") || k === "none" ? k : "Arrow" + k));
} else {
  post("/reset").then(() => {
    let busy = false;
    setInterval(async () => { if (!busy) { busy = true; try { await post("/act?action=" + actionOfHeld()); } finally { busy = false; } } }, 1000 / 15);
  });
}
</script></body></html>
"""


def serve(model, game: str, seed: int = 0, port: int = 8000, actions: dict | None = None) -> None:
    """Serve the play page until Ctrl-C (``actions``: as :class:`PlaySession`'s)."""
    server = make_server(PlaySession(model, game, seed, actions=actions), port)
    print(f"play inside the model at http://127.0.0.1:{server.server_address[1]}/  (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    finally:
        server.server_close()
