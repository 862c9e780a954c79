"""Headless Chromium for the `browser` tests: Debian's package, driven by Playwright for Python.

Playwright's own browser download cannot work here (no internet beyond the package registries), so it
is pointed at the system's Chromium (`executable_path`).  `tools/ensure_chromium.sh` (run by `make test`)
installs it where it is missing; without it the tests skip, and fail under MRR_HIL_REQUIRE_BROWSER=1
(as CI sets)."""
from __future__ import annotations

import os
import shutil
from urllib.parse import urlparse

import pytest

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
LOCAL_HOSTS = {"127.0.0.1", "localhost", "[::1]", "::1"}


def chromium_path() -> str | None:
    explicit = os.environ.get("MRR_HIL_CHROMIUM")
    if explicit:
        return explicit
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


def require_chromium() -> str:
    path = chromium_path()
    if path is None:
        msg = "no Chromium: `make test` installs Debian's chromium package (apt) where it can; set MRR_HIL_CHROMIUM"
        if os.environ.get("MRR_HIL_REQUIRE_BROWSER") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def cut_off_the_internet(context) -> list[str]:
    """Abort every request that leaves this machine; returns the list the aborted URLs go to."""
    aborted: list[str] = []

    def handle(route) -> None:
        url = route.request.url
        host = urlparse(url).hostname or ""
        if url.startswith(("data:", "blob:", "about:")) or host in LOCAL_HOSTS:
            route.continue_()
        else:
            aborted.append(url)
            route.abort("internetdisconnected")

    context.route("**/*", handle)
    return aborted
