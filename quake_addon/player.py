"""`quake serve`: the web player (``player/``) and one experience folder over local HTTP.

Layout served: ``/`` the player's static files (three.js and Rapier from
``player/node_modules``, installed by scripts/setup.sh from
``player/package-lock.json``), ``/experience/`` the experience folder
(``experience.glb``, ``experience_live.glb``, ``audio.mp3``, ...).  The page
``/index.html?src=experience/`` plays it; ``&mode=live`` simulates it.
Browsers count ``localhost`` as a secure context, so WebXR works there; a
headset on the network needs HTTPS (a static host) or a forwarded port
(``adb reverse tcp:8000 tcp:8000``).
"""
from __future__ import annotations

import functools
import http.server
import threading
import urllib.parse
from pathlib import Path

from .errors import QuakeError

PLAYER_DIR = Path(__file__).resolve().parents[1] / "player"
EXPERIENCE_PREFIX = "/experience/"
NEEDED_MODULES = ("three/build/three.module.js", "@dimforge/rapier3d-compat/dist/rapier.mjs")


def check_player(player_dir: Path = PLAYER_DIR) -> Path:
    for rel in NEEDED_MODULES:
        if not (player_dir / "node_modules" / rel).is_file():
            raise QuakeError(f"the player's JavaScript packages are missing ({rel}): run scripts/setup.sh",
                             player_dir)
    return player_dir


def check_experience(folder) -> Path:
    folder = Path(folder)
    if not folder.is_dir():
        raise QuakeError("experience folder not found", folder)
    if not (folder / "experience.glb").is_file():
        raise QuakeError("not an experience folder (no experience.glb): make one with `quake build`", folder)
    return folder


class _Handler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".js": "text/javascript", ".mjs": "text/javascript", ".glb": "model/gltf-binary",
                      ".wasm": "application/wasm", ".mp3": "audio/mpeg", ".wav": "audio/wav",
                      ".json": "application/json"}

    def __init__(self, *args, player_dir: Path, experience_dir: Path, quiet: bool, **kwargs):
        self.player_dir, self.experience_dir, self.quiet = player_dir, experience_dir, quiet
        super().__init__(*args, directory=str(player_dir), **kwargs)

    def translate_path(self, path: str) -> str:
        clean = urllib.parse.urlsplit(path).path
        if clean.startswith(EXPERIENCE_PREFIX):
            rel = urllib.parse.unquote(clean[len(EXPERIENCE_PREFIX):])
            target = (self.experience_dir / rel).resolve()
            if self.experience_dir.resolve() in target.parents or target == self.experience_dir.resolve():
                return str(target)
            return str(self.experience_dir / "__outside__")
        return super().translate_path(path)

    def end_headers(self):
        self.send_header("Cache-Control", "no-store")   # a rebuilt experience is picked up on reload
        super().end_headers()

    def log_message(self, fmt, *args):
        if not self.quiet:
            super().log_message(fmt, *args)


def make_server(experience_dir, *, host: str = "127.0.0.1", port: int = 8000, quiet: bool = True,
                player_dir: Path = PLAYER_DIR) -> http.server.ThreadingHTTPServer:
    """An HTTP server for the player and ``experience_dir`` (``port`` 0: any free port)."""
    handler = functools.partial(_Handler, player_dir=check_player(Path(player_dir)),
                                experience_dir=check_experience(experience_dir).resolve(), quiet=quiet)
    try:
        return http.server.ThreadingHTTPServer((host, port), handler)
    except OSError as exc:
        raise QuakeError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); try --port", experience_dir) from None


def player_url(server, mode: str = "baked") -> str:
    host, port = server.server_address[:2]
    host = "localhost" if host in ("127.0.0.1", "0.0.0.0", "::") else host
    return f"http://{host}:{port}/index.html?src=experience/" + ("&mode=live" if mode == "live" else "")


def serve_in_thread(experience_dir, **kwargs):
    """Start a server in a daemon thread (tests, benchmarks); returns it (call ``shutdown()``)."""
    server = make_server(experience_dir, **kwargs)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


__all__ = ["make_server", "serve_in_thread", "player_url", "check_player", "check_experience", "PLAYER_DIR"]
