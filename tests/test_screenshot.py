"""Renders the dashboard for real: ``gcs replay RUN --serve`` in headless Chromium (WebGL through
SwiftShader, the recipe in ../shared/RECIPES.md), then checks the screenshot shows the flight.

Skipped only when Chromium (/usr/bin/chromium) or Playwright is not installed; CI installs both
(.ci/run), so there it runs. ``python -m tests.test_screenshot RUN OUT.png`` renders any recording
the same way (that is how docs/dashboard.png is made).
"""

from __future__ import annotations

import importlib.util
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from gcs.record import dashboard
from tests.helpers import free_tcp_port, wait_for

if TYPE_CHECKING:
    from playwright.sync_api import ViewportSize

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-quic", "--no-first-run"]
VIEWPORT: ViewportSize = {"width": 1600, "height": 1000}
#: Software rendering on 2 cores takes 20-40 s to draw the first frame; this bounds the wait.
RENDER_DEADLINE_S = 200.0
#: One screenshot may take this long, ms: a frame rendered in software under load is slow.
SCREENSHOT_TIMEOUT_MS = 120_000
#: Pixels of the flight's colour a drawn dashboard shows at least (the 3D path, 4 channels' lines).
MIN_FLIGHT_PIXELS = 3000


def colour_pixels(rgb: np.ndarray, color: tuple[int, int, int], tol: int = 40) -> int:
    """How many pixels of an (H, W, 3) uint8 image are within ``tol`` of ``color`` on every channel."""
    d = np.abs(rgb.astype(np.int16) - np.array(color, dtype=np.int16))
    return int(np.count_nonzero(np.all(d <= tol, axis=-1)))


def _decode(png: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"))


def render_dashboard(runs: list[Path], out_png: Path, *, work_dir: Path, controller: str = "hodfc",
                     deadline_s: float = RENDER_DEADLINE_S) -> np.ndarray:
    """Serve ``runs`` with ``gcs replay --serve``, open the web viewer in headless Chromium, wait until
    the flight is drawn (the controller's colour covers MIN_FLIGHT_PIXELS and two polls agree), save
    the screenshot to ``out_png``; returns it as an (H, W, 3) array. Always stops what it started."""
    from playwright.sync_api import sync_playwright

    web, grpc = free_tcp_port(), free_tcp_port()
    server = subprocess.Popen([sys.executable, "-m", "gcs", "replay", *map(str, runs), "--serve", "--out",
                               str(work_dir), "--web-port", str(web), "--grpc-port", str(grpc)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    color = dashboard.controller_color(controller)
    try:
        assert server.stdout is not None
        lines = [server.stdout.readline() for _ in range(2)]
        if not lines[1].startswith("open http://127.0.0.1:"):
            server.wait(20)
            raise AssertionError(f"gcs replay --serve did not serve: {lines} {server.stderr.read()!r}")
        url = lines[1].split()[1] + "&renderer=webgl"
        wait_for(lambda: _accepts(web), 30.0, "the web viewer's HTTP port")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(url, wait_until="load")
                page.wait_for_selector("canvas", timeout=60_000)
                deadline = time.monotonic() + deadline_s
                previous = -1
                while True:
                    # A software-rendered WebGL frame on a busy 2-core machine can take longer than
                    # playwright's 30 s default; the deadline below bounds the whole wait.
                    png = page.screenshot(timeout=SCREENSHOT_TIMEOUT_MS)
                    img = _decode(png)
                    drawn = colour_pixels(img, color)
                    if drawn >= MIN_FLIGHT_PIXELS and abs(drawn - previous) <= 0.02 * drawn:
                        break
                    if time.monotonic() > deadline:
                        out_png.write_bytes(png)
                        raise AssertionError(f"the dashboard did not draw the flight within {deadline_s:g} s "
                                             f"({drawn} pixels of its colour; last frame in {out_png})")
                    previous = drawn
                    page.wait_for_timeout(2000)
                out_png.write_bytes(png)
                return img
            finally:
                browser.close()
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(20)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait(10)
        for stream in (server.stdout, server.stderr):
            if stream is not None:
                stream.close()


def _accepts(port: int) -> bool:
    import socket

    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def _display_stack_missing() -> str | None:
    if not CHROMIUM.exists():
        return f"{CHROMIUM} is not installed (apt-get install chromium)"
    if importlib.util.find_spec("playwright") is None:
        return "playwright is not installed (pip install playwright; never `playwright install`)"
    return None


@pytest.mark.display
@pytest.mark.skipif(_display_stack_missing() is not None, reason=str(_display_stack_missing()))
def test_dashboard_renders_a_flight(tmp_path: Path) -> None:
    from tests.test_report_replay import make_flight

    run = make_flight(tmp_path / "20260101T000000Z_hodfc_circle", "hodfc", 0.2, n_track=1200)
    img = render_dashboard([run], tmp_path / "dashboard.png", work_dir=tmp_path / "replay")
    assert (tmp_path / "dashboard.png").stat().st_size > 50_000
    assert img.shape == (VIEWPORT["height"], VIEWPORT["width"], 3)
    # Not blank: a drawn dashboard varies a lot; the loading screen is nearly uniform white.
    assert float(img.std()) > 25.0, float(img.std())
    assert colour_pixels(img, dashboard.controller_color("hodfc")) >= MIN_FLIGHT_PIXELS
    # The geofence box is drawn in the 3D view (left 40 % of the window).
    assert colour_pixels(img[:, : VIEWPORT["width"] * 2 // 5], dashboard.GEOFENCE_COLOR) > 500


@pytest.mark.display
@pytest.mark.skipif(_display_stack_missing() is not None, reason=str(_display_stack_missing()))
def test_fleet_dashboard_renders_every_vehicle(tmp_path: Path) -> None:
    """``gcs replay FLEET`` draws the three vehicles of a fleet in one 3-D view, each in its own colour
    (drone1's channel plots in the first tab)."""
    from gcs.runtime.fleet import FleetResult, VehicleResult, write_fleet_json
    from tests.test_fleet_dashboard_cli import fly_vehicle

    fleet = tmp_path / "20260101T000000Z_hodfc_circle"
    names = ("drone1", "drone2", "drone3")
    results = []
    for name, x in zip(names, (-1.0, 0.0, 1.0), strict=True):
        folder = fly_vehicle(fleet, name, 0.2, 900, offset_enu_m=(x, 0.0, 0.3 * x), vehicles=names)
        metrics = json.loads((folder / "metrics.json").read_text())
        results.append(VehicleResult(name, folder, "completed", "landed", metrics))
    write_fleet_json(FleetResult(fleet, results))  # as a fleet flight ends: what makes the folder a fleet
    img = render_dashboard([fleet], tmp_path / "fleet.png", work_dir=tmp_path / "replay")
    assert float(img.std()) > 25.0, float(img.std())
    world = img[:, : VIEWPORT["width"] * 2 // 5]
    for name in names:
        # Each vehicle's flown path, body and heading in the 3-D view (a few hundred pixels each).
        assert colour_pixels(world, dashboard.vehicle_color(name)) > 200, name
    assert colour_pixels(world, dashboard.GEOFENCE_COLOR) > 500


def main(argv: list[str]) -> int:
    """``python -m tests.test_screenshot RUN [RUN_B] OUT.png [CONTROLLER]``: render recordings to a PNG."""
    import tempfile

    if len(argv) < 2:
        print(main.__doc__)
        return 2
    *runs, out = argv if argv[-1] not in dashboard.CONTROLLER_COLORS else argv[:-1]
    controller = argv[-1] if argv[-1] in dashboard.CONTROLLER_COLORS else "hodfc"
    with tempfile.TemporaryDirectory() as work:
        render_dashboard([Path(r) for r in runs], Path(out), work_dir=Path(work), controller=controller)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
