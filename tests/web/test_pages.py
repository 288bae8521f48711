"""The web clients in a real browser (Debian's chromium, headless, through Playwright)
against the real platform processes, fed by the simulator.

Router, gateway, tracking, parking and the API (serving ``web/dist``) each run as their
own process. The test process is the field: the simulator's vehicles (``car-0`` ..
``car-2``, as ``parkwise feed`` publishes them, but without its random spot changes) and
the spot sensors, whose reports it publishes itself so that every count is known. Each
page is checked for console errors and saved as a screenshot in ``docs/screenshots/``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest

from field.feed import feed
from services.api.auth import Authority
from services.api.settings import ApiSettings
from services.runtime.bus import BusSettings
from services.runtime.bus.zenoh_bus import ZenohBus
from shared.keys import SiteKeys
from shared.site import load_site

try:
    from playwright.sync_api import Browser, Page, sync_playwright
except ImportError:  # pragma: no cover - a dev extra
    sync_playwright = None  # type: ignore[assignment]

ROOT = Path(__file__).resolve().parents[2]
DIST = ROOT / "web" / "dist"
SHOTS = Path(os.environ.get("PARKWISE_SCREENSHOTS", ROOT / "docs" / "screenshots"))
CHROMIUM = Path(os.environ.get("PARKWISE_CHROMIUM", "/usr/bin/chromium"))
SITE = load_site(ROOT / "deploy" / "sites" / "uab-campus.geojson")
KEYS = SiteKeys(SITE.id)
SENSOR_OF_SPOT = {s.spot: s.id for s in SITE.sensors}
VEHICLE = "car-0"
LOW_BATTERY = "S20"
# the initial state: every other spot occupied, five free spots in each zone
OCCUPIED = {s.id: k % 2 == 0 for k, s in enumerate(SITE.sensors)}
# what a browser says when the API it talks to is down (only expected while it is)
OUTAGE_NOISE = ("WebSocket connection to", "net::ERR_CONNECTION_REFUSED")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Field:
    """The simulated field on Zenoh: the feed's vehicles and the spot sensors' reports."""

    def __init__(self, endpoint: str) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.bus: ZenohBus = self.run(ZenohBus.open(BusSettings(connect=[endpoint])))
        self.seq: Counter[str] = Counter()
        self.vehicles: Any = None

    def run(self, coro: Any, timeout_s: float = 30.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def wait_for_gateway(self) -> None:
        for key in (KEYS.occupancy_report("S01"), KEYS.rssi_report("obu-0")):
            assert self.run(self.bus.wait_for_subscribers(key, timeout_s=20)), key

    def occupancy(self, sensor: str, occupied: bool, battery_v: float = 3.05) -> None:
        self.seq[sensor] += 1
        report = {
            "v": 1,
            "sensor": sensor,
            "seq": self.seq[sensor],
            "ts_ms": time.time_ns() // 1_000_000,
            "occupied": occupied,
            "battery_v": battery_v,
        }
        self.run(self.bus.publish(KEYS.occupancy_report(sensor), orjson.dumps(report)))

    def raw(self, key: str, payload: bytes) -> None:
        self.run(self.bus.publish(key, payload))

    def start_vehicles(self, n: int) -> None:
        job = feed(SITE, self.bus, vehicles=n, occupancy=False, start_within_s=0.5, seed=3)
        self.vehicles = asyncio.run_coroutine_threadsafe(job, self.loop)

    def close(self) -> None:
        if self.vehicles is not None:
            self.vehicles.cancel()
        with contextlib.suppress(Exception):
            self.run(self.bus.close(), 10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


class Platform:
    """The platform's processes, the API's URL, and the field feeding them."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.api_port = _free_port()
        self.url = f"http://127.0.0.1:{self.api_port}"
        self.env = {
            **os.environ,
            "PARKWISE_BUS_CONNECT": f'["{self.endpoint}"]',
            "DATABASE_URL": f"sqlite:///{tmp / 'parking.db'}",
            "PARKWISE_API_PORT": str(self.api_port),
            "PARKWISE_API_STATIC_DIR": str(DIST),
        }
        self.env.pop("PARKWISE_BUS_LISTEN", None)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._field: Field | None = None

    @property
    def field(self) -> Field:
        assert self._field is not None, "the platform is not up"
        return self._field

    def start(self, name: str, *args: str) -> None:
        log = (self.tmp / f"{name}.log").open("ab")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            env=self.env,
            stdout=log,
            stderr=log,
            cwd=ROOT,
        )
        log.close()

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")[-3000:]

    def up(self) -> None:
        self.start("router", "router", "--listen", self.endpoint)
        host, port = self.endpoint.removeprefix("tcp/").split(":")
        deadline = time.monotonic() + 15
        while True:
            try:
                socket.create_connection((host, int(port)), timeout=0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, self.log("router")
                time.sleep(0.05)
        self.start("gateway", "gateway", "uab-campus")
        self.start("tracking", "tracking", "uab-campus")
        self.start("parking", "parking", "uab-campus")
        self.start_api()
        self._field = Field(self.endpoint)
        self.field.wait_for_gateway()
        self.reset_spots(wait=False)
        # two refusals for the dashboard: an unknown sensor, a truncated message
        bad = {"v": 1, "station": "obu-x", "vehicle": "car-x", "seq": 1, "ts_ms": _now_ms()}
        bad["readings"] = [{"sensor": "S99", "rssi_dbm": -60.0}]
        self.field.raw(KEYS.rssi_report("obu-x"), orjson.dumps(bad))
        self.field.raw(KEYS.occupancy_report("S07"), b'{"v": 1, "sensor": "S07", "seq"')
        self.field.start_vehicles(3)
        self.wait(lambda: self.zone("Z1")["free"] == 5 and self.zone("Z2")["free"] == 5)

    def reset_spots(self, wait: bool = True) -> None:
        """Every spot as in ``OCCUPIED`` (and one sensor's battery low)."""
        for sensor, occupied in OCCUPIED.items():
            self.field.occupancy(sensor, occupied, 2.45 if sensor == LOW_BATTERY else 3.05)
        if wait:
            self.wait(lambda: self.zone("Z1")["free"] == 5 and self.zone("Z2")["free"] == 5)

    def start_api(self) -> None:
        self.start("api", "api", "--site", "uab-campus")
        deadline = time.monotonic() + 30
        while True:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return
            api = self.procs["api"]
            assert time.monotonic() < deadline and api.poll() is None, self.log("api")
            time.sleep(0.1)

    def stop(self, name: str) -> None:
        proc = self.procs.pop(name)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=8)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def down(self) -> None:
        if self._field is not None:
            self._field.close()
        for name in reversed(list(self.procs)):
            self.stop(name)

    def check_alive(self) -> None:
        for name, proc in self.procs.items():
            assert proc.poll() is None, f"{name} died:\n{self.log(name)}"

    # --- the API, as an operator ---------------------------------------------------------

    @functools.cached_property
    def operator(self) -> dict[str, str]:
        out = httpx.post(
            f"{self.url}/api/v1/auth/token", data={"username": "operator", "password": "parkwise"}
        )
        out.raise_for_status()
        return {"Authorization": f"Bearer {out.json()['access_token']}"}

    def get(self, path: str) -> Any:
        out = httpx.get(f"{self.url}/api/v1{path}", headers=self.operator, timeout=5)
        out.raise_for_status()
        return out.json()

    def zone(self, zone: str) -> dict[str, Any]:
        return self.get(f"/zones/{zone}")  # type: ignore[no-any-return]

    def wait(self, predicate: Any, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, "timed out"
            time.sleep(0.1)


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


@pytest.fixture(scope="module", autouse=True)
def prerequisites() -> None:
    """What these tests need, checked before anything starts: a failure, never a skip."""
    if not (DIST / "index.html").is_file():
        pytest.fail(f"the web clients are not built in {DIST}: run `make web`")
    if sync_playwright is None:
        pytest.fail("playwright is not installed: `make setup` installs the dev extras")
    if not (CHROMIUM.is_file() and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(
            f"chromium not found at {CHROMIUM}: `make setup` installs Debian's chromium "
            "(apt-get install -y chromium), or set PARKWISE_CHROMIUM to a Chromium binary"
        )


@pytest.fixture(scope="module")
def platform(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Platform]:
    p = Platform(tmp_path_factory.mktemp("web-platform"))
    try:
        p.up()
        yield p
    finally:
        p.down()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        try:
            yield b
        finally:
            b.close()


class Console:
    """Console errors and uncaught exceptions of a page."""

    def __init__(self, page: Page) -> None:
        self.errors: list[str] = []
        page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))

    def check(self, allow: tuple[str, ...] = ()) -> None:
        bad = [e for e in self.errors if not any(a in e for a in allow)]
        assert not bad, bad


@contextlib.contextmanager
def open_page(browser: Browser, width: int, height: int) -> Iterator[tuple[Page, Console]]:
    context = browser.new_context(viewport={"width": width, "height": height})
    page = context.new_page()
    page.set_default_timeout(15_000)
    console = Console(page)
    try:
        yield page, console
    finally:
        context.close()


def shot(page: Page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


def test_index_links_the_three_clients(platform: Platform, browser: Browser) -> None:
    with open_page(browser, 1280, 800) as (page, console):
        page.goto(platform.url + "/")
        links = page.locator("nav a").evaluate_all("els => els.map(e => e.getAttribute('href'))")
        assert links == ["driver.html", "panel.html", "dashboard.html"]
        console.check()


def test_driver_pairs_follows_its_car_and_is_guided_again_when_the_spot_goes(
    platform: Platform, browser: Browser
) -> None:
    code = Authority(ApiSettings(), SITE.id).pairing_code(VEHICLE)
    with open_page(browser, 390, 844) as (page, console):
        page.goto(f"{platform.url}/driver.html?vehicle={VEHICLE}")
        page.fill("#code", code)
        page.click("#pair button")
        page.wait_for_selector("#vehicle-id:has-text('car-0')")
        page.wait_for_selector("#link[data-state=live]")
        # the live position, with its confidence radius, and the car moving
        page.wait_for_selector("#map[data-ts]", timeout=30_000)
        first = page.eval_on_selector("#map", "el => ({...el.dataset})")
        assert float(first["radius"]) > 0
        assert page.inner_text("#accuracy").startswith("± ")
        page.wait_for_function(
            """([lat, lon]) => {
                const d = document.getElementById("map").dataset;
                const dy = (d.lat - lat) * 111_195, dx = (d.lon - lon) * 83_300;
                return Math.hypot(dx, dy) > 3;
            }""",
            arg=[float(first["lat"]), float(first["lon"])],
            timeout=20_000,
        )
        assert page.locator(".vehicle-icon.own").count() == 1
        # find me a spot: the spot, its route, distance and ETA
        page.click("#find")
        page.wait_for_selector("#map[data-guided-spot]")
        spot = page.inner_text("#guide-spot")
        assert spot in SENSOR_OF_SPOT
        assert not OCCUPIED[SENSOR_OF_SPOT[spot]]
        assert page.locator("path.route").count() == 1
        assert page.inner_text("#guide-dist").endswith("m")
        assert page.inner_text("#guide-eta")[-1] in "sn"  # "12 s" or "2 min"
        # the spot is taken by someone else: the page asks again and goes elsewhere
        platform.field.occupancy(SENSOR_OF_SPOT[spot], True)
        page.wait_for_function(
            "old => document.getElementById('guide-spot').textContent !== old",
            arg=spot,
            timeout=5_000,
        )
        again = page.inner_text("#guide-spot")
        assert again in SENSOR_OF_SPOT and again != spot
        assert "no longer free" in page.inner_text("#message")
        assert platform.get("/sites")[0]["holds"] == 1
        page.wait_for_timeout(600)  # let the map settle on the new route
        shot(page, "driver")
        # parked: the hold is released
        page.click("#parked")
        page.wait_for_selector("#message:has-text('Parked at')")
        platform.wait(lambda: platform.get("/sites")[0]["holds"] == 0, 5)
        assert page.is_visible("#find")
        console.check()
    platform.field.occupancy(SENSOR_OF_SPOT[spot], False)


def test_driver_map_draws_tiles_when_the_site_has_a_tile_url(
    platform: Platform, browser: Browser
) -> None:
    tile = (DIST / "vendor" / "leaflet" / "images" / "layers.png").read_bytes()
    tiles: list[str] = []

    def with_tiles(route: Any) -> None:
        sites = route.fetch().json()
        sites[0]["tile_url"] = "https://tiles.test/{z}/{x}/{y}.png"
        route.fulfill(json=sites)

    def serve_tile(route: Any) -> None:
        tiles.append(route.request.url)
        route.fulfill(body=tile, content_type="image/png")

    code = Authority(ApiSettings(), SITE.id).pairing_code("car-1")
    with open_page(browser, 390, 844) as (page, console):
        page.route("**/api/v1/sites", with_tiles)
        page.route("https://tiles.test/**", serve_tile)
        page.goto(f"{platform.url}/driver.html?vehicle=car-1&code={code}")
        page.click("#pair button")
        page.wait_for_selector("#map.with-tiles img.leaflet-tile-loaded")
        assert tiles and all(t.endswith(".png") for t in tiles)
        page.wait_for_selector("#map[data-ts]", timeout=30_000)
        console.check()


def test_panel_shows_a_change_within_a_second(platform: Platform, browser: Browser) -> None:
    with open_page(browser, 1920, 1080) as (page, console):
        page.goto(f"{platform.url}/panel.html?panel=P1&key=dev-P1")
        line = page.locator(".line[data-zone=Z1]")
        line.wait_for()
        assert page.locator(".line").count() == 2
        assert "key=" not in page.url  # kept on the device, not shown in the address
        assert page.locator(".line[data-zone=Z1] .arrow svg").get_attribute("aria-label") == "left"
        platform.wait(lambda: platform.zone("Z1")["free"] == 5)
        page.wait_for_selector(".line[data-zone=Z1][data-free='5']")
        assert page.is_hidden("#banner")
        # a free spot of Z1 is taken
        sensor = next(s.id for s in SITE.sensors if s.zone == "Z1" and not OCCUPIED[s.id])
        t0 = time.monotonic()
        platform.field.occupancy(sensor, True)
        page.wait_for_selector(".line[data-zone=Z1][data-free='4']", timeout=1_000)
        elapsed = time.monotonic() - t0
        assert elapsed < 1.0, elapsed
        print(f"occupancy report on Zenoh -> panel digit: {1000 * elapsed:.0f} ms")
        assert line.locator(".count").inner_text().strip() == "4"
        # the configuration is remembered on the device
        page.goto(f"{platform.url}/panel.html")
        page.wait_for_selector(".line[data-zone=Z1][data-free='4']")
        page.wait_for_selector("#panel-name:has-text('Entrance panel')")
        page.wait_for_selector(".line[data-zone=Z1] .zone small:has-text('North-west row')")
        # a full zone says FULL, an almost full one (90 % occupied) says so
        field = platform.field
        for s in SITE.sensors:
            if s.zone == "Z2":
                field.occupancy(s.id, True)
        page.wait_for_selector(".line[data-zone=Z2][data-status=full] .count:text-is('FULL')")
        shot(page, "panel")
        for s in [s for s in SITE.sensors if s.zone == "Z1" and not OCCUPIED[s.id]][:4]:
            field.occupancy(s.id, True)
        page.wait_for_selector(".line[data-zone=Z1][data-status=almostFull][data-free='1']")
        assert "ALMOST FULL" in page.inner_text(".line[data-zone=Z1] .count")
        console.check()
    platform.reset_spots()


def test_panel_with_a_wrong_key_asks_for_its_configuration(
    platform: Platform, browser: Browser
) -> None:
    with open_page(browser, 1920, 1080) as (page, console):
        page.goto(f"{platform.url}/panel.html?panel=P1&key=not-the-key")
        page.wait_for_selector("#setup-error:has-text('refused')")
        assert page.input_value("#panel-id") == "P1"
        assert page.evaluate("localStorage.getItem('parkwise.panel')") is None
        console.check()


def test_dashboard_login_health_rejects_and_closing_a_spot(
    platform: Platform, browser: Browser
) -> None:
    with open_page(browser, 1920, 1080) as (page, console):
        page.goto(f"{platform.url}/dashboard.html")
        page.fill("#username", "operator")
        page.fill("#password", "parkwise")
        page.click("#login button")
        page.wait_for_selector("body[data-ready]")
        page.wait_for_selector("#link[data-state=live]")
        assert page.inner_text("#who") == "operator"
        # spots by status, live vehicles with their trail
        page.wait_for_selector("path.spot-A02[data-status=free]")
        page.wait_for_selector("path.spot-A01[data-status=occupied]")
        page.wait_for_function("document.querySelectorAll('.vehicle-icon').length === 3")
        # sensor health and refusals
        page.wait_for_selector(f"#sensors td:text-is('{LOW_BATTERY}')")
        assert "low battery" in page.inner_text("#sensors")
        page.wait_for_selector("#rejects td:text-is('unknown_sensor')")
        page.wait_for_selector("#rejects td:text-is('malformed_json')")
        assert page.locator("#chart .uplot").count() == 1
        assert page.locator(".zone-card").count() == 2
        # close a spot from the map, with a reason; it shows as closed and is audited
        spot = "B05"
        page.click(f"path.spot-{spot}")
        page.fill(".spot-pop input[name=reason]", "roadworks until Friday")
        page.click(".spot-pop button[data-action=close]")
        page.wait_for_selector(f"path.spot-{spot}[data-status=closed]")
        page.wait_for_selector(".spot-pop button[data-action=reopen]")
        page.wait_for_selector(f"#audit tr:has-text('{spot}'):has-text('roadworks until Friday')")
        page.wait_for_selector(".zone-card[data-zone=Z2]:has-text('1 closed')")
        assert platform.get(f"/spots/{spot}")["status"] == "closed"
        page.click(".leaflet-popup-close-button")  # the whole map in the screenshot
        page.wait_for_selector(".spot-pop", state="detached")
        # cars come and go: each zone frame is a point of the occupancy chart
        field = platform.field
        points = int(page.get_attribute("#chart", "data-points") or 0)
        free_z1 = [s.id for s in SITE.sensors if s.zone == "Z1" and not OCCUPIED[s.id]]
        for sensor in free_z1[:3]:
            field.occupancy(sensor, True)
            page.wait_for_timeout(700)
        field.occupancy(SENSOR_OF_SPOT["B02"], True)
        page.wait_for_function(
            "n => +document.getElementById('chart').dataset.points >= n", arg=points + 4
        )
        page.wait_for_selector(".zone-card[data-zone=Z1]:has-text('2 / 10 free')")
        page.wait_for_timeout(1000)
        shot(page, "dashboard")
        # and reopened
        page.click(f"path.spot-{spot}")
        page.click(".spot-pop button[data-action=reopen]")
        page.wait_for_selector(f"path.spot-{spot}:not([data-status=closed])")
        assert platform.get(f"/spots/{spot}")["status"] != "closed"
        page.wait_for_selector(f"#audit tr:has-text('reopen'):has-text('{spot}')")
        console.check()
    platform.reset_spots()


def test_panel_says_its_data_is_stale_when_the_feed_drops_and_recovers(
    platform: Platform, browser: Browser
) -> None:
    with open_page(browser, 1920, 1080) as (page, console):
        page.goto(f"{platform.url}/panel.html?panel=P1&key=dev-P1")
        page.wait_for_selector(".line[data-zone=Z2]")
        page.wait_for_selector("body:not(.stale)")
        platform.stop("api")
        try:
            page.wait_for_selector("#banner:has-text('STALE')", timeout=5_000)
            assert "stale" in (page.get_attribute("body", "class") or "")
            page.wait_for_selector("#banner:has-text('s old')")
            page.wait_for_timeout(2_000)  # an honest age on the banner
            shot(page, "panel-stale")
        finally:
            platform.start_api()
        # back: fresh data, no banner (the backoff is at most a few seconds by now)
        page.wait_for_selector("#banner", state="hidden", timeout=20_000)
        page.wait_for_selector("body:not(.stale)")
        platform.check_alive()
        console.check(allow=OUTAGE_NOISE)
