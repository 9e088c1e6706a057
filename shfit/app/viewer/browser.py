"""The page in a headless browser: Debian's ``chromium`` and ``chromium-driver`` driven by
selenium through the system chromedriver (``SE_OFFLINE``: selenium-manager never
downloads a driver or a browser), software WebGL2 (SwiftShader through ANGLE), a
throw-away profile, no network. What the viewer tests and ``experiments/bench_viewer.py``
open the page with, and a user's script can too (``headless_chromium()``, then
``drv.get(page.as_uri() + "?mode=orbit&...")`` and ``window.shfitViewer.snapshot()``).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import tempfile
from contextlib import contextmanager

__all__ = ["CHROMIUM", "CHROMEDRIVER", "FLAGS", "available", "headless_chromium"]

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
#: Software WebGL2 (SwiftShader through ANGLE), no network, a fixed window.
FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-background-networking",
         "--disable-component-update", "--no-first-run", "--window-size=1280,900")


def available() -> bool:
    """Whether chromium, chromedriver and selenium are all there."""
    return (os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK)
            and importlib.util.find_spec("selenium") is not None)


@contextmanager
def headless_chromium():
    """A selenium Chrome driver on the system chromium, quit (and its profile removed)
    on exit. Raises RuntimeError when `available` is False."""
    if not available():
        raise RuntimeError(f"no {CHROMIUM}, {CHROMEDRIVER} or selenium (Debian: apt install"
                           " chromium chromium-driver; pip install selenium)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # selenium-manager must never download anything
    profile = tempfile.mkdtemp(prefix="shfit-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in (*FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        yield drv
    finally:
        drv.quit()
        shutil.rmtree(profile, ignore_errors=True)
