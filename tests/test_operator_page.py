"""The operator page (GET /) and the offline /docs in a real browser: headless Chromium from Debian's
packages under Playwright, the network beyond this machine cut off (tests/browser.py).

The service is the API tests' (tests/test_api.py: lockstep simulation, a real uvicorn).  One opening is
started from the page, its phase seen to change, then the page's e-stop latches it."""
from __future__ import annotations

import os
import re

import pytest

from browser import cut_off_the_internet, require_chromium
from test_api import TOKEN, LiveServer

pytestmark = pytest.mark.browser

playwright_sync = pytest.importorskip("playwright.sync_api")
expect = playwright_sync.expect


@pytest.fixture(scope="module")
def browser():
    path = require_chromium()
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, headless=True, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def offline_page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    aborted = cut_off_the_internet(context)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    yield page, aborted, errors
    context.close()


def test_operator_page_starts_an_opening_and_the_estop_latches(tmp_path, offline_page):
    page, aborted, errors = offline_page
    with LiveServer(tmp_path / "data") as srv:
        page.goto(srv.url + "/")
        expect(page).to_have_title("mrr-hil operator")
        expect(page.locator("#health")).to_have_text("ok", timeout=10_000)
        expect(page.locator("#stream")).to_have_text(re.compile("telemetry: .*Hz"), timeout=10_000)
        expect(page.locator("#joints tbody tr")).to_have_count(5)
        # Without the token the opening cannot be started; the e-stop needs none.
        expect(page.locator("#open")).to_be_disabled()
        page.click("#estop")
        expect(page.locator("#estop-state")).to_have_text(re.compile("E-STOP LATCHED"), timeout=5_000)
        assert srv.client.get("/health").json()["estop"]["latched"]

        # The token, typed once: kept in the session across a reload, never in the page's storage for good.
        page.fill("#token", TOKEN)
        page.click("#token-form button[type=submit]")
        page.reload()
        expect(page.locator("#open")).to_be_enabled()
        assert page.evaluate("sessionStorage.getItem('mrr-hil-token')") == TOKEN
        assert page.evaluate("localStorage.length") == 0
        page.click("#estop-reset")
        expect(page.locator("#estop-state")).to_have_text("e-stop not latched", timeout=10_000)
        expect(page.locator("#health")).to_have_text("ok", timeout=10_000)

        page.fill("#target", "60")
        page.click("#open")
        expect(page.locator("#task-status")).to_have_text(re.compile("queued|running"), timeout=10_000)
        tid = page.locator("#task-id").inner_text()
        assert srv.client.get(f"/tasks/{tid}").json()["request"]["target_angle_deg"] == 60
        # The phase changes as the task goes (live, from /telemetry).
        expect(page.locator("#task-phase")).to_have_text(re.compile("approach|grasp|estimate"), timeout=60_000)
        expect(page.locator("#joints tbody tr").first).to_contain_text(re.compile("ACTIVE|POST_ACTIVE|PASSIVE"))
        if os.environ.get("MRR_HIL_SCREENSHOT"):           # docs/operator-page.png: a task well under way
            expect(page.locator("#task-phase")).to_have_text(re.compile("pull"), timeout=120_000)
            page.wait_for_timeout(3000)
            page.screenshot(path=os.environ["MRR_HIL_SCREENSHOT"], full_page=True)

        page.click("#estop")
        expect(page.locator("#estop-state")).to_have_text(re.compile("E-STOP LATCHED"), timeout=5_000)
        expect(page.locator("#health")).to_have_text("e-stopped", timeout=5_000)
        expect(page.locator("#task-status")).to_have_text("failed", timeout=20_000)
        h = srv.client.get("/health").json()
        assert h["estop"]["latched"] and h["estop"]["reason"] == "operator page"
        assert all(j.status.state.name == "ESTOP" for j in srv.service.system.owner.joints)
        t = srv.client.get(f"/tasks/{tid}").json()
        assert t["status"] == "failed" and "operator page" in t["errors"][-1]["detail"]

        # The task list links the finished task's recording, and the link serves it.
        link = page.locator(f"#task-list tr[data-id='{tid}'] a.recording")
        expect(link).to_have_attribute("href", f"/tasks/{tid}/recording.mcap", timeout=60_000)   # once built
        r = page.request.get(srv.url + link.get_attribute("href"))
        assert r.status == 200 and r.body()[:8] == b"\x89MCAP0\r\n"

        # Reset from the page (token), the latch is gone.
        page.click("#estop-reset")
        expect(page.locator("#estop-state")).to_have_text("e-stop not latched", timeout=10_000)
        assert not srv.client.get("/health").json()["estop"]["latched"]
        page.goto("about:blank")      # ends the page's telemetry stream: the server then stops at once
    assert aborted == [] and errors == []


def test_docs_render_without_the_internet(tmp_path, offline_page):
    page, aborted, errors = offline_page
    with LiveServer(tmp_path / "data") as srv:
        page.goto(srv.url + "/docs")
        expect(page.locator(".swagger-ui .info .title")).to_contain_text("mrr-hil", timeout=15_000)
        expect(page.locator(".opblock-summary-path", has_text="/tasks/open-door")).to_be_visible()
        assert aborted == [] and errors == []
        # ReDoc too (its "API docs by Redocly" footer image is the one thing it would fetch from afar).
        page.goto(srv.url + "/redoc")
        expect(page.locator("h1", has_text="mrr-hil")).to_be_visible(timeout=15_000)
        assert all(u.endswith((".svg", ".png")) for u in aborted), aborted
        # curl and scripts still get the JSON index at /
        r = srv.client.get("/")
        assert r.json()["docs"] == "/docs"
        page.goto("about:blank")
    assert errors == []
