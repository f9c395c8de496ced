"""The browser viewer at /viewer (issue 12), driven in headless Chromium by Playwright
against a real service serving the shipped model: load the page, forecast on a shared
object, wait for the stream to end, check that the canvas changes between frames, that the
service's errors are shown as they are and that the page logged no error. The screenshot is
kept as docs/viewer.png."""

import shutil

import pytest

from interdiff_client import Client
from tests.servers import ROOT, SHIPPED_ENV, Service

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
KEY = "viewer-test-key"
# Headless and offline: no GPU (WebGL through SwiftShader), no background connections.
ARGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
        "--use-angle=swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (pip install '.[dev]')")
    if CHROMIUM is None:
        pytest.skip("no chromium binary (Debian: apt-get install chromium; .ci/run does)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def service(tmp_path_factory, data_root):
    s = Service(tmp_path_factory.mktemp("viewer"), INTERDIFF_API_KEYS=KEY,
                **SHIPPED_ENV).wait_ready(timeout=180)
    yield s
    s.stop()


def _watch(page) -> list[str]:
    problems: list[str] = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    return problems


def _canvas(page) -> bytes:
    return page.locator("#view").screenshot()


def _go_to_frame(page, i: int) -> None:
    page.evaluate("""i => { const s = document.getElementById('frame');
        s.value = String(i); s.dispatchEvent(new Event('input')); }""", i)
    page.wait_for_timeout(300)  # a few animation frames


def test_viewer_streams_a_forecast_and_draws_it(browser, service, data_root):
    with Client(service.url, api_key=KEY) as c:
        obj = c.register_object(data_root / "omomo/objects/largebox/largebox.obj")["object_id"]
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    problems = _watch(page)
    # The key as a returning user has it: remembered by the page from an earlier visit.
    page.add_init_script(f"localStorage.setItem('interdiff.key', '{KEY}')")
    page.goto(f"{service.url}/viewer/?object={obj}")
    page.wait_for_function("document.getElementById('example').options.length > 0")
    assert page.input_value("#key") == KEY
    page.fill("#horizon", "50")
    page.fill("#samples", "2")
    page.click("#run")
    page.wait_for_function("/^(done|error)/.test(document.getElementById('status')"
                           ".textContent)", timeout=120_000)
    assert page.text_content("#status").startswith("done"), page.text_content("#error")
    assert page.locator("#windows tbody tr").count() == 2  # 25 + 25 frames
    assert "sample 1" in page.text_content("#legend")
    _go_to_frame(page, 0)  # the first past frame
    past = _canvas(page)
    _go_to_frame(page, 40)  # 30 frames into the forecast
    future = _canvas(page)
    assert past != future
    assert page.text_content("#frame-label").startswith("forecast +31")
    page.screenshot(path=str(ROOT / "docs" / "viewer.png"))
    assert problems == []


def test_viewer_shows_the_services_errors_as_they_are(browser, service):
    page = browser.new_page()
    problems = _watch(page)
    page.goto(f"{service.url}/viewer/?object=obj_{'0' * 24}")
    page.wait_for_function("document.getElementById('example').options.length > 0")
    page.fill("#key", "wrong key")
    page.click("#run")
    page.wait_for_function("document.getElementById('status').textContent === 'error'")
    shown = page.text_content("#error")
    assert "HTTP 401" in shown and '"code":"unauthenticated"' in shown
    page.fill("#key", KEY)
    page.click("#run")
    page.wait_for_function("document.getElementById('error').textContent.includes('404')")
    assert '"field":"object_id"' in page.text_content("#error")
    # Failed fetches are logged by Chromium itself as console errors; nothing else may be.
    assert all("Failed to load resource" in p for p in problems), problems
