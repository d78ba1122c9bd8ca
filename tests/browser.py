"""Headless Chromium for the tests that open pages (the report, the documentation site)."""

from __future__ import annotations

import shutil

import pytest


def headless_chromium(width: int, height: int):
    """A Selenium Chrome driver on Debian's ``chromium``; skips the test when it is absent."""
    webdriver = pytest.importorskip("selenium.webdriver")
    if shutil.which("chromium") is None or shutil.which("chromedriver") is None:
        pytest.skip("chromium / chromium-driver are not installed (.ci/run installs them)")
    options = webdriver.ChromeOptions()
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"):
        options.add_argument(flag)
    options.add_argument(f"--window-size={width},{height}")
    options.binary_location = shutil.which("chromium")
    service = webdriver.ChromeService(executable_path=shutil.which("chromedriver"))
    return webdriver.Chrome(options=options, service=service)
