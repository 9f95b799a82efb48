"""Printing and checking an HTML page in a real browser: Debian's ``chromium`` driven by Playwright.

Playwright's Python package drives the system's Chromium (``executable_path``;
``bash scripts/setup.sh`` installs Debian's ``chromium``), so nothing is
downloaded at run or test time.  :func:`print_pdf` opens the page from disk,
collects console errors and images that did not load, takes a screenshot and
prints the page to an A4 PDF (atomically).  ``$QUAKE_CHROMIUM`` names another
Chromium binary.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..atomic import atomic_path
from ..errors import QuakeError

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def chromium_path() -> str:
    """The Chromium binary to drive; a clear error when there is none."""
    env = os.environ.get("QUAKE_CHROMIUM")
    if env:
        if not Path(env).is_file():
            raise QuakeError("$QUAKE_CHROMIUM does not name a file", env)
        return env
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    raise QuakeError("no Chromium found to print the PDF: run bash scripts/setup.sh (installs Debian's chromium), "
                     "set $QUAKE_CHROMIUM, or pass --no-pdf")


def print_pdf(html_path, pdf_path, *, screenshot=None, timeout_s: float = 60.0) -> dict:
    """Open ``html_path`` in Chromium, check it, print it to ``pdf_path`` (A4); returns what the browser saw.

    Returns {"console_errors": [...], "images": n, "broken_images": [src...], "pages": n, "pdf_bytes": n,
    "screenshot": path or None}.
    """
    try:
        from playwright.sync_api import Error as PlaywrightError, sync_playwright
    except ImportError as exc:      # pragma: no cover - the lock file installs it
        raise QuakeError(f"Playwright is not installed ({exc}); run bash scripts/setup.sh") from None
    html_path, pdf_path = Path(html_path).resolve(), Path(pdf_path)
    exe = chromium_path()
    errors: list[str] = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"],
                                         timeout=timeout_s * 1000)
            try:
                page = browser.new_page(viewport={"width": 900, "height": 1270})
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(html_path.as_uri(), wait_until="load", timeout=timeout_s * 1000)
                images = page.eval_on_selector_all(
                    "img", "els => els.map(e => [e.getAttribute('src'), e.complete && e.naturalWidth > 0])")
                shot = None
                if screenshot is not None:
                    with atomic_path(screenshot) as tmp:
                        page.screenshot(path=str(tmp), full_page=True)
                    shot = str(screenshot)
                with atomic_path(pdf_path) as tmp:
                    page.pdf(path=str(tmp), format="A4", print_background=True, prefer_css_page_size=True)
            finally:
                browser.close()
    except PlaywrightError as exc:
        raise QuakeError(f"Chromium could not print the page: {str(exc).splitlines()[0]}", html_path) from None
    data = pdf_path.read_bytes()
    return {"console_errors": errors, "images": len(images), "broken_images": [s for s, ok in images if not ok],
            "pages": count_pdf_pages(data), "pdf_bytes": len(data), "screenshot": shot, "chromium": exe}


def count_pdf_pages(data: bytes) -> int:
    """Pages of a PDF (Chromium writes one ``/Type /Page`` object per page)."""
    import re
    return len(re.findall(rb"/Type\s*/Page(?![a-zA-Z])", data))


__all__ = ["print_pdf", "chromium_path", "count_pdf_pages"]
