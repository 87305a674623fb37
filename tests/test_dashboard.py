"""The operator dashboard in headless Chromium (Debian's, driven by Playwright): it follows
the small scene's build job live to completion, and the map page draws the top view.
Screenshots go to tests/artifacts/."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from shapely.geometry import Point, mapping, shape

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip
ARTIFACTS = Path(__file__).parent / "artifacts"


def _signed_in(svc_stack) -> str:
    """The operator's link fragment: the page moves the token into the tab's session."""
    return "#token=" + svc_stack.operator_headers["Authorization"].split(" ", 1)[1]


def _rings(geom) -> list[list[list[float]]]:
    """Every ring (outer, then holes) of a Polygon or MultiPolygon, as the API gives them."""
    return [[list(c) for c in ring] for poly in getattr(geom, "geoms", [geom])
            for ring in mapping(poly)["coordinates"]]  # fmt: skip


def _page_accepting_dialogs(browser):
    """A new page that accepts every confirm() and keeps what each asked."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    asked: list[str] = []

    def accept(d):
        asked.append(d.message)
        d.accept()

    page.on("dialog", accept)
    return page, asked


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed")
    ARTIFACTS.mkdir(exist_ok=True)
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


def test_dashboard_follows_the_build_and_draws_the_map(browser, svc_stack, svc_build_job):
    job_id = svc_build_job["job_id"]
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.goto(f"{svc_stack.base_url}/dashboard/jobs/{job_id}{_signed_in(svc_stack)}")
    assert "#token" not in page.url  # taken out of the address bar (and its history)
    samples: list[tuple[str, float, str]] = []
    shot_running = False
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline:
        page.wait_for_selector("[data-state]", timeout=30_000)
        state = page.get_attribute("[data-state]", "data-state")
        progress = float(page.get_attribute(".bar", "data-progress"))
        samples.append((state, progress, page.inner_text("#stage")))
        if state == "running" and 0.1 < progress < 0.9 and not shot_running:
            page.screenshot(path=ARTIFACTS / "dashboard_job_running.png", full_page=True)
            shot_running = True
        if state in ("succeeded", "failed"):
            break
        page.wait_for_timeout(1000)
    page.wait_for_timeout(700)  # one more poll renders the result card
    page.screenshot(path=ARTIFACTS / "dashboard_job_done.png", full_page=True)
    assert state == "succeeded", page.inner_text("#failure") + svc_stack.tail("worker")

    # The page showed the job moving through its stages, and the bar never went back.
    running = [s for s in samples if s[0] == "running"]
    assert any(0.0 < p < 1.0 for _, p, _ in running), samples[:20]
    assert len({stage for _, _, stage in running}) >= 2, samples[:20]
    assert all(a[1] <= b[1] for a, b in zip(samples, samples[1:], strict=False)), samples
    assert "zz_corrupt.jpg" in page.inner_text("#outcome")  # the skipped photo is reported
    assert "published" in page.inner_text("#log").lower()

    page.goto(f"{svc_stack.base_url}/dashboard/")
    page.wait_for_selector(f"tr[data-job='{job_id}']")
    page.screenshot(path=ARTIFACTS / "dashboard_jobs.png", full_page=True)

    page.goto(f"{svc_stack.base_url}/dashboard/maps/small")
    page.wait_for_selector("canvas[data-drawn]", timeout=120_000)
    cams = int(page.get_attribute("#topview", "data-drawn"))
    assert cams >= 40
    # Pixels that are neither the white background nor empty: the view was drawn.
    inked = page.evaluate(
        """() => { const c = document.getElementById('topview');
             const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
             let n = 0; for (let i = 0; i < d.length; i += 4)
               if (d[i+3] > 0 && (d[i] < 200 || d[i+1] < 200 || d[i+2] < 200)) n++;
             return n / (c.width * c.height); }"""
    )
    assert inked > 0.02, inked
    assert page.inner_text("#stats").count("yes (GCP)") == 1
    # The never-seen area as the builder wrote it (none: nothing drawn, nothing said).
    fp = httpx.get(f"{svc_stack.base_url}/v1/maps/small/floorplan.geojson", timeout=60).json()
    rings = sum((_rings(shape(f["geometry"])) for f in fp["features"]
                 if f["properties"]["kind"] == "unknown"), [])  # fmt: skip
    assert page.get_attribute("#topview", "data-unknown") == str(len(rings))
    assert ("never seen" in page.inner_text("#tvnote")) == bool(rings)
    page.screenshot(path=ARTIFACTS / "dashboard_map.png", full_page=True)
    page.close()


def test_dashboard_top_view_draws_the_unknown_area(browser, svc_stack, svc_unknown_map):
    """A floor plan with an `unknown` area (never seen by a camera): the top view's data
    carries its rings, the page fills them hatched grey-blue and the legend names them."""
    m, unknown = svc_unknown_map["map"], svc_unknown_map["unknown"]
    tv = httpx.get(f"{svc_stack.base_url}/v1/maps/{m}/qa/topview", timeout=300,
                   headers=svc_stack.operator_headers).json()  # fmt: skip
    expected = _rings(unknown)
    assert len(expected) >= 2  # two corners
    assert sorted(tv["unknown"]) == sorted(json.loads(json.dumps(expected)))
    assert tv["unknown_m2"] == pytest.approx(unknown.area, abs=0.01)
    assert len(tv["obstacles"]) >= 1 and len(tv["boundary"]) == 1  # the rest as before

    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.goto(f"{svc_stack.base_url}/dashboard/maps/{m}{_signed_in(svc_stack)}")
    page.wait_for_selector("canvas[data-drawn]", timeout=120_000)
    assert page.get_attribute("#topview", "data-unknown") == str(len(expected))
    assert "unknown (never seen)" in page.inner_text(".legend")
    page.wait_for_function("() => document.getElementById('tvnote').textContent.length > 0")
    assert "m² never seen" in page.inner_text("#tvnote")

    # Pixels well inside the area, read back from the canvas at the page's own scale.
    inner = unknown.buffer(-0.15)
    x0, z0, x1, z1 = inner.bounds
    pts = [[float(x), float(z)] for x in np.arange(x0, x1, 0.05) for z in np.arange(z0, z1, 0.05)
           if inner.contains(Point(x, z))]  # fmt: skip
    assert len(pts) > 100
    rgb = page.evaluate(
        """([pts, extent]) => { const c = document.getElementById('topview');
             const g = c.getContext('2d'), W = c.clientWidth, k = c.width / W;
             const s = W / (extent[2] - extent[0]);
             return pts.map(([x, z]) => Array.from(g.getImageData(
               Math.floor((x - extent[0]) * s * k), Math.floor((z - extent[1]) * s * k), 1, 1).data)); }""",
        [pts, tv["extent"]],
    )
    # Grey-blue (blue above red): neither the white background, the yellow-to-red coverage,
    # the grey obstacles nor the dark points alone.
    bluish = [p for p in rgb if p[3] == 255 and p[2] - p[0] >= 15]
    assert len(bluish) > 0.8 * len(rgb), rgb[:20]
    hatch = [p for p in rgb if p[2] - p[0] >= 40]  # the darker diagonals
    assert 0.05 * len(rgb) < len(hatch) < 0.7 * len(rgb), len(hatch) / len(rgb)
    page.screenshot(path=ARTIFACTS / "dashboard_map_unknown.png", full_page=True)
    page.locator("#topview").screenshot(path=ARTIFACTS / "dashboard_topview_unknown.png")
    page.close()


def test_dashboard_shows_why_a_job_failed(browser, svc_stack):
    # A photo damaged in the store (the upload would have refused it): the worker says why.
    job_id = svc_stack.submit_stored("broken", {"0001.jpg": b"\xff\xd8\xff not a photo"})
    page = browser.new_page(viewport={"width": 1280, "height": 700})
    page.goto(f"{svc_stack.base_url}/dashboard/jobs/{job_id}{_signed_in(svc_stack)}")
    page.wait_for_selector("[data-state='failed']", timeout=120_000)
    page.wait_for_selector("#error")
    assert "no readable photo" in page.inner_text("#error")
    assert "skipped 0001.jpg" in page.inner_text("#log")
    assert page.is_visible("#retry") and not page.is_visible("#cancel")
    page.screenshot(path=ARTIFACTS / "dashboard_job_failed.png", full_page=True)
    page.close()


def test_dashboard_asks_for_the_operator_token(browser, svc_stack):
    """Without the token the dashboard shows no data and asks for it; a wrong one is
    refused; the right one, typed in, opens the job list."""
    page = browser.new_page(viewport={"width": 1280, "height": 700})
    page.goto(f"{svc_stack.base_url}/dashboard/")
    page.wait_for_selector("#signin")
    assert "needs the operator token" in page.inner_text("#signin")
    page.fill("#tokeninput", "not-the-token")
    page.click("#tokenform button")
    page.wait_for_selector("#signin")
    assert "not the operator token" in page.inner_text("#signin")
    page.fill("#tokeninput", svc_stack.operator_headers["Authorization"].split(" ", 1)[1])
    page.click("#tokenform button")
    page.wait_for_selector("tr[data-job]", timeout=30_000)
    page.screenshot(path=ARTIFACTS / "dashboard_signin.png", full_page=True)
    page.close()


def test_dashboard_makes_an_earlier_version_current(browser, svc_stack, svc_versioned_map):
    """Rollback from the map page: each version that is not current has a "make current"
    button; after the operator confirms, the list marks it current and says who was
    current before."""
    map_id, (v1, v2) = svc_versioned_map("small-rollback-dashboard")
    page, asked = _page_accepting_dialogs(browser)
    page.goto(f"{svc_stack.base_url}/dashboard/maps/{map_id}{_signed_in(svc_stack)}")
    page.wait_for_selector("#versionlist")
    row = page.inner_text(f"#versionlist tbody[data-version='{v2}']")
    assert "(current)" in row and f"from {v1}: +3 / −0 photos, +1 / −0 obstacles" in row, row
    # The top view shows what v2 changed against v1: its 3 added photos' cameras ringed,
    # the obstacle it added filled green.
    page.wait_for_function("() => document.getElementById('changes').textContent.length > 0")
    assert page.get_attribute("#topview", "data-changes-photos") == "3"
    assert page.get_attribute("#topview", "data-changes-obstacles") == "1/0"
    assert f"Version {v2} against {v1}: 3 photos added" in page.inner_text("#changes")
    page.locator("#topview").screenshot(path=ARTIFACTS / "dashboard_version_changes.png")
    assert page.locator(f"button.make-current[data-version='{v2}']").count() == 0
    page.click(f"button.make-current[data-version='{v1}']")
    page.wait_for_selector("#history", timeout=20_000)
    assert len(asked) == 1 and f"version {v1}" in asked[0]
    assert f"version {v1} made current (was {v2})" in page.inner_text("#history")
    page.wait_for_function(
        f"() => document.querySelector(\"#versionlist tbody[data-version='{v1}']\")"
        ".textContent.includes('(current)')",
        timeout=20_000,
    )
    assert page.locator(f"button.make-current[data-version='{v2}']").count() == 1
    # v1 came from nothing: the top view (redrawn for it) shows no changes.
    page.wait_for_function("() => document.getElementById('changes').textContent === ''")
    m = httpx.get(f"{svc_stack.base_url}/v1/maps/{map_id}", headers=svc_stack.operator_headers)
    assert m.json()["current_version"] == v1
    page.locator("#versions").screenshot(path=ARTIFACTS / "dashboard_rollback.png")
    page.screenshot(path=ARTIFACTS / "dashboard_rollback_page.png", full_page=True)
    page.close()


def test_dashboard_merges_two_maps_into_a_new_one(browser, svc_stack, svc_versioned_map):
    """The map page's merge form: another map and a new id; an id that is taken is refused
    with the API's reason and queues nothing; a new id queues the merge job and opens its
    page, where the operator can follow or cancel it (cancelled here: the API and worker
    tests run merges themselves). The worker takes no job meanwhile, so the merge is still
    queued when it is cancelled; then it drops the job."""
    a, _ = svc_versioned_map("small-merge-a")
    b, _ = svc_versioned_map("small-merge-b")
    page, asked = _page_accepting_dialogs(browser)
    page.goto(f"{svc_stack.base_url}/dashboard/maps/{a}{_signed_in(svc_stack)}")
    page.wait_for_selector(f"#mergewith option[value='{b}']", state="attached")
    assert page.locator(f"#mergewith option[value='{a}']").count() == 0  # not with itself
    page.select_option("#mergewith", b)
    page.fill("#mergeinto", b)  # one of the two: refused, nothing queued
    page.click("#mergeform button")
    page.wait_for_function(
        "() => document.getElementById('mergenote').textContent.startsWith('Not merged')"
    )
    assert "422" in page.inner_text("#mergenote") and "new map id" in page.inner_text("#mergenote")
    page.locator("#mergeform").locator("..").screenshot(
        path=ARTIFACTS / "dashboard_merge_refused.png"
    )
    jobs = httpx.get(
        f"{svc_stack.base_url}/v1/jobs?map=small-merged", headers=svc_stack.operator_headers
    )
    assert jobs.json()["jobs"] == []
    with svc_stack.worker_paused():
        page.fill("#mergeinto", "small-merged")
        page.click("#mergeform button")
        page.wait_for_url("**/dashboard/jobs/*", timeout=20_000)
        job_id = page.url.rsplit("/", 1)[1]
        page.wait_for_selector("[data-state='queued']")
        assert "merge" in page.inner_text("main") and "small-merged" in page.inner_text("main")
        assert len(asked) == 2 and f"Merge {a} and {b} into the new map small-merged" in asked[1]
        page.screenshot(path=ARTIFACTS / "dashboard_merge_job.png", full_page=True)
        page.click("#cancel")
        # the note stays through the page's rebuild, beside the job's new state
        page.wait_for_function(
            "() => document.querySelector(\"[data-state='failed']\")"
            " && document.getElementById('control').textContent === 'cancelled'"
        )
        assert "cancelled by an operator" in page.inner_text("#error")
        page.wait_for_timeout(1500)  # three more polls: the note is still there
        assert page.inner_text("#control") == "cancelled" and not page.is_visible("#cancel")
        page.screenshot(path=ARTIFACTS / "dashboard_merge_cancelled.png", full_page=True)
    job = httpx.get(
        f"{svc_stack.base_url}/v1/jobs/{job_id}", headers=svc_stack.operator_headers
    ).json()
    assert (job["kind"], job["map_id"]) == ("merge", "small-merged")
    assert (job["state"], job["error"]) == ("failed", "cancelled by an operator"), job
    page.close()


def test_dashboard_lists_the_floors_connectors_and_sets_a_lift(
    browser, svc_stack, svc_built_map, tmp_path
):
    """A map of two floors (the small map's bundle with the two-floor navigation of
    tests/test_levels_navigation.py): the Floors card lists the stairs found from the
    photos; the operator sets a lift there, which routes avoiding the stairs then take,
    and removes it again."""
    from test_levels_navigation import STOREY, _cloud

    from contracts import mapstore
    from pipeline.navigation.build import build_navigation

    store = svc_stack.store()
    work = tmp_path
    bundle = work / "bundle"
    mapstore.fetch(store, svc_built_map["map_id"], None, bundle)
    shutil.rmtree(bundle / "nav")
    points, cams = _cloud()
    build_navigation(work / "nav-src", points=points, camera_centers=cams)
    shutil.copytree(work / "nav-src" / "nav", bundle / "nav")
    mapstore.publish(store, "floors-dash", bundle)
    page, asked = _page_accepting_dialogs(browser)
    page.goto(f"{svc_stack.base_url}/dashboard/maps/floors-dash{_signed_in(svc_stack)}")
    page.wait_for_selector("#connectorlist tr")
    assert "found from the photos" in page.inner_text("#connectorlist")
    assert page.locator("button.remove-connector").count() == 0  # found stairs stay
    page.fill("#liftid", "lift-dash")
    page.fill("#liftx", "1.0")
    page.fill("#liftz", "6.0")
    page.click("#liftform button")
    page.wait_for_selector("#connectorlist tr[data-id='lift-dash']")
    assert "set by an operator" in page.inner_text("#connectorlist tr[data-id='lift-dash']")
    page.locator("#liftform").locator("..").screenshot(path=ARTIFACTS / "dashboard_floors.png")
    body = {"from": {"position": [1.0, 0.0, 1.0]}, "to": {"position": [2.0, STOREY, 6.0]},
            "avoid": ["stairs"]}  # fmt: skip
    url = f"{svc_stack.base_url}/v1/maps/floors-dash/route"
    r = httpx.post(url, json=body, headers=svc_stack.operator_headers, timeout=60).json()
    assert "lift" in [i["action"] for i in r["instructions"]], r
    page.click("#connectorlist tr[data-id='lift-dash'] button.remove-connector")
    page.wait_for_selector("#connectorlist tr[data-id='lift-dash']", state="detached")
    assert asked and "lift-dash" in asked[-1]
    listed = httpx.get(f"{svc_stack.base_url}/v1/maps/floors-dash/connectors", timeout=30).json()
    assert [c["kind"] for c in listed["connectors"]] == ["stairs"]
