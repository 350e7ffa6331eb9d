"""Print a rendered report to PDF with headless Chromium (its print stylesheet applies).

Chromium is found on PATH (``chromium``, ``chromium-browser``, ``google-chrome``) or
named by ``WASTE_AUDIT_CHROMIUM``. It is optional: without it ``--pdf`` is refused
before any work, with how to install it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from audit.core.errors import ConfigError
from audit.core.files import OutputError, atomic_write_bytes

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: Seconds one print may take (a 3 MB report prints in about 3 s here).
TIMEOUT_S = 180


def find_browser() -> str:
    """The Chromium executable, or ConfigError saying how to get one."""
    named = os.environ.get("WASTE_AUDIT_CHROMIUM")
    if named:
        found = shutil.which(named)
        if not found:
            raise ConfigError(f"WASTE_AUDIT_CHROMIUM={named!r} is not an executable",
                              "point it at a Chromium binary, or unset it")
        return found
    for name in BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    raise ConfigError("--pdf needs headless Chromium, and none was found on PATH "
                      f"(looked for {', '.join(BROWSERS)})",
                      "install it (Debian/Ubuntu: apt-get install chromium) or drop --pdf; "
                      "the HTML report prints the same from any browser")


def print_pdf(html: Path, out: Path, browser: str | None = None) -> Path:
    """Print ``html`` to ``out`` (written whole or not at all); returns ``out``."""
    browser = browser or find_browser()
    with tempfile.TemporaryDirectory() as work:
        tmp = Path(work) / "report.pdf"
        try:
            proc = subprocess.run(
                [browser, "--headless", "--no-sandbox", "--disable-gpu",
                 "--no-pdf-header-footer", f"--user-data-dir={Path(work) / 'profile'}",
                 f"--print-to-pdf={tmp}", Path(html).resolve().as_uri()],
                capture_output=True, text=True, timeout=TIMEOUT_S, check=False)
        except subprocess.TimeoutExpired:
            raise OutputError(f"{browser} took over {TIMEOUT_S} s to print {html}",
                              "open the HTML report and print it from a browser") from None
        data = tmp.read_bytes() if tmp.is_file() else b""
        if proc.returncode != 0 or not data.startswith(b"%PDF"):
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1][:200]
            raise OutputError(f"{browser} could not print {html} to PDF (exit "
                              f"{proc.returncode}: {last})",
                              "open the HTML report and print it from a browser")
    return atomic_write_bytes(out, data)
