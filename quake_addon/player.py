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


#: Chromium flags for headless playback: WebGL on SwiftShader (no GPU needed), sound without a click
CHROMIUM_ARGS = ("--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--autoplay-policy=no-user-gesture-required")


def player_snapshot(experience_dir, png, *, mode: str = "baked", play_s: float = 3.0, timeout_s: float = 120.0,
                    viewport=(960, 540)) -> dict:
    """Play ``experience_dir`` in headless Chromium for ``play_s`` s and save a screenshot to ``png``.

    Returns the player's state (``window.quakePlayer``) and the console
    errors; raises a QuakeError when the page does not load.
    """
    from playwright.sync_api import Error as PlaywrightError, sync_playwright

    from .atomic import atomic_path
    from .hazard.browser import chromium_path
    server = serve_in_thread(experience_dir, port=0)
    errors: list[str] = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium_path(), headless=True, args=list(CHROMIUM_ARGS),
                                         timeout=timeout_s * 1000)
            try:
                page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(player_url(server, mode), timeout=timeout_s * 1000)
                page.wait_for_function("window.quakePlayer && (window.quakePlayer.ready || "
                                       "window.quakePlayer.errors.length > 0)", timeout=timeout_s * 1000)
                page.click("#play")
                page.wait_for_function(f"window.quakePlayer.animTime >= {float(play_s)} || "
                                       "window.quakePlayer.finished || window.quakePlayer.errors.length > 0",
                                       timeout=timeout_s * 1000)
                state = page.evaluate("window.quakePlayer")
                with atomic_path(png) as tmp:
                    page.screenshot(path=str(tmp))
            finally:
                browser.close()
    except PlaywrightError as exc:
        raise QuakeError(f"the player did not run in Chromium: {str(exc).splitlines()[0]}", experience_dir) from None
    finally:
        server.shutdown()
        server.server_close()
    state.pop("frameTimes", None)
    return {"state": state, "console_errors": errors, "screenshot": str(png)}


__all__ = ["player_snapshot", "CHROMIUM_ARGS", "make_server", "serve_in_thread", "player_url", "check_player", "check_experience", "PLAYER_DIR"]
