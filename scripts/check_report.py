"""Open an HTML report in headless Chromium and confirm every image renders.

Usage: python scripts/check_report.py REPORT.html [--screenshot OUT.png]

A copy of the page gets a small script that, after load, records how many <img> elements
decoded (naturalWidth > 0); Chromium's --dump-dom prints the resulting DOM. Exits 1 when an
image is broken or the page has none. Needs Debian's `chromium` package.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PROBE = """<script>
window.addEventListener('load', () => {
  const imgs = Array.from(document.images);
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 0).length;
  document.body.setAttribute('data-images', imgs.length + '/' + ok);
});
</script>"""
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--virtual-time-budget=10000",
]


def check(report: Path, screenshot: Path | None = None) -> tuple[int, int]:
    """(images on the page, images that rendered)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise FileNotFoundError("chromium is not installed (apt-get install chromium)")
    with tempfile.TemporaryDirectory() as tmp:
        page = Path(tmp) / report.name
        page.write_text(report.read_text().replace("</body>", PROBE + "</body>"))
        base = [chromium, *FLAGS, f"--user-data-dir={tmp}/profile"]
        dom = subprocess.run(
            [*base, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120
        ).stdout
        if screenshot is not None:
            subprocess.run(
                [*base, f"--screenshot={screenshot}", "--window-size=1400,2000", page.as_uri()],
                capture_output=True,
                timeout=120,
            )
    m = re.search(r'data-images="(\d+)/(\d+)"', dom)
    if m is None:
        raise RuntimeError(f"{report}: the page did not finish loading in Chromium")
    return int(m.group(1)), int(m.group(2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--screenshot", type=Path)
    args = ap.parse_args()
    total, ok = check(args.report, args.screenshot)
    print(f"{args.report}: {ok} of {total} images rendered")
    return 0 if total > 0 and ok == total else 1


if __name__ == "__main__":
    sys.exit(main())
