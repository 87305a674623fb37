"""The mobile web client (web/, served at /app/) in headless Chromium at a phone's size,
against the real services (Redis, a Celery worker, the gateway) and a map of the small
rendered scene built through the queue: locate me with a rendered query photo, pick a
place, swipe the instructions, "I am lost" with a second photo, "Go elsewhere" to the
place of a third photo, "not found" for negative photos, failed and slow requests, and
what the page keeps (nothing). Screenshots of every screen go to tests/artifacts/mobile/."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest
from shapely.geometry import LineString, Point, shape

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
WEB_DIST = ROOT / "web" / "dist"
CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip
SHOTS = Path(__file__).parent / "artifacts" / "mobile"
PHONE = {"width": 360, "height": 740}


@pytest.fixture(scope="module")
def phone_browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed")
    if not (WEB_DIST / "index.html").exists():
        pytest.fail("web/dist is not built: run scripts/setup.sh (npm ci && npm run build in web/)")
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


def _phone(browser, **kw):
    """A fresh page in its own context (no shared cache or storage), sized like a phone."""
    ctx = browser.new_context(viewport=PHONE, device_scale_factor=2, is_mobile=True,
                              has_touch=True, **kw)  # fmt: skip
    page = ctx.new_page()
    page.set_default_timeout(60_000)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.errors = errors  # type: ignore[attr-defined]
    return page


def _shot(page, name: str) -> None:
    page.screenshot(path=SHOTS / f"{name}.png", full_page=True)


def _screen(page) -> str:
    return page.get_attribute("body", "data-screen") or ""


def _queries(scene: Path, *variants: str) -> list[dict]:
    qs = json.loads((scene / "ground_truth" / "queries.json").read_text())
    return [q for q in qs if q["variant"] in variants]


@pytest.fixture(scope="module")
def mobile_map(svc_stack, svc_built_map, small_scene) -> dict:
    """Two named places on free floor of the map's own floor plan, far apart, and the
    positive query photos that localise and route to the first of them (checked over HTTP
    first, so that the browser flow below does not depend on which photo stands where
    the floor plan has floor)."""
    base = svc_stack.base_url
    m = svc_built_map["map_id"]
    fp = httpx.get(f"{base}/v1/maps/{m}/floorplan.geojson", timeout=60).json()
    walkable = [shape(f["geometry"]) for f in fp["features"]
                if f["properties"]["kind"] == "walkable"][0]  # fmt: skip
    free = walkable.buffer(-0.4)
    part = max(getattr(free, "geoms", [free]), key=lambda g: g.area)
    a = part.representative_point()
    inner = part.buffer(-0.1)
    inner = max(getattr(inner, "geoms", [inner]), key=lambda g: g.area)
    b = max((Point(c) for c in inner.exterior.coords), key=lambda c: c.distance(a))
    pois = [
        {"id": "m-desk", "name": "Lockers", "position": [a.x, 0.0, a.y]},
        {"id": "m-exit", "name": "Emergency exit", "position": [b.x, 0.0, b.y]},
    ]
    for poi in pois:
        r = httpx.post(f"{base}/v1/maps/{m}/pois", json=poi, timeout=30,
                       headers=svc_stack.operator_headers)  # fmt: skip
        assert r.status_code == 201, r.text
    good = []
    for q in _queries(small_scene, "mapping", "lighting"):
        data = (small_scene / "queries" / q["name"]).read_bytes()
        loc = httpx.post(f"{base}/v1/maps/{m}/localize", timeout=120,
                         files={"image": (q["name"], data, "image/jpeg")}).json()  # fmt: skip
        if not loc["found"]:
            continue
        ok = True
        for poi in pois:
            body = {"from": {"position": loc["position"]}, "to": {"poi": poi["id"]},
                    "heading_deg": loc["heading_deg"]}  # fmt: skip
            r = httpx.post(f"{base}/v1/maps/{m}/route", json=body, timeout=60)
            ok = ok and r.status_code == 200 and len(r.json()["instructions"]) >= 2
        if ok:
            good.append({**q, "located": loc["position"]})
        if len(good) == 3:
            break
    assert len(good) >= 2, "fewer than two query photos localise and route on this map"
    # The destination of the walk: the place farther from the first photo (more steps).
    here = np.array(good[0]["located"])[::2]
    dest = max(pois, key=lambda p: float(np.linalg.norm(np.array(p["position"])[::2] - here)))
    return {"map": m, "pois": pois, "good": good, "dest": dest}


def _locate(page, scene: Path, q: dict, input_id: str = "#photo") -> None:
    page.set_input_files(input_id, str(scene / "queries" / q["name"]))


def _wait_idle(page) -> None:
    """Until the page is no longer busy (the status line shows no spinner)."""
    page.wait_for_function(
        "() => document.getElementById('status').dataset.kind !== 'busy'", timeout=120_000
    )


def _swipe_left(page, selector: str) -> None:
    """A real touch swipe from right to left (Chromium's input pipeline, via CDP)."""
    box = page.locator(selector).bounding_box()
    cdp = page.context.new_cdp_session(page)
    y = box["y"] + box["height"] / 3
    x0, x1 = box["x"] + box["width"] * 0.85, box["x"] + box["width"] * 0.15
    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": x0, "y": y}]})
    for t in np.linspace(0, 1, 8)[1:]:
        x = x0 + (x1 - x0) * t
        cdp.send(
            "Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": [{"x": x, "y": y}]}
        )
    cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
    cdp.detach()


def _remaining(page) -> float:
    return float(page.get_attribute("#remaining", "data-remaining"))


def _xz(attr: str) -> np.ndarray:
    v = [float(t) for t in attr.split(",")]
    return np.array([v[0], v[2]])


def test_locate_choose_route_swipe_lost_elsewhere(
    phone_browser, svc_stack, mobile_map, small_scene
):
    first, second = mobile_map["good"][0], mobile_map["good"][1]
    page = _phone(phone_browser)
    page.goto(f"{svc_stack.base_url}/app/?map={mobile_map['map']}")
    dest = mobile_map["dest"]
    page.wait_for_selector(f"#places button[data-poi='{dest['id']}']", state="attached")
    assert _screen(page) == "locate"
    _shot(page, "01_start")

    # Locate me: the position and heading on the minimap.
    _locate(page, small_scene, first)
    page.wait_for_selector("#screen-here:not([hidden])", timeout=120_000)
    _wait_idle(page)
    drawn = page.get_attribute("#minimap-here", "data-drawn") or ""
    assert "me" in drawn and "plan" in drawn, drawn
    assert "arrow points the way you face" in page.inner_text("#where")
    assert page.evaluate("document.documentElement.scrollWidth") <= PHONE["width"]
    _shot(page, "02_located")

    # Destination: search the named places.
    page.fill("#place-search", dest["name"][:4].lower())
    names = page.locator("#places button").all_inner_texts()
    assert len(names) == 1 and names[0].startswith(dest["name"]), names
    _shot(page, "03_destination_search")
    page.click(f"#places button[data-poi='{dest['id']}']")
    page.wait_for_selector("#screen-route:not([hidden])")
    _wait_idle(page)
    assert page.inner_text("#dest-name") == dest["name"]
    steps = page.locator("#steps li.step")
    n = steps.count()
    assert n >= 2
    start = _xz(page.get_attribute("#screen-route", "data-from"))
    assert np.linalg.norm(start - np.array(first["located"])[::2]) < 0.3
    assert "path" in (page.get_attribute("#minimap-route", "data-drawn") or "")
    total = _remaining(page)
    assert total > 0 and "to go" in page.inner_text("#remaining")
    # Photos are fetched lazily: the step shown and the next one, no further.
    page.wait_for_function("() => document.querySelector('#steps li .photo[data-loaded]')")
    with_img = page.evaluate(
        "() => [...document.querySelectorAll('#steps li')].map(li => !!li.querySelector('img'))"
    )
    assert with_img[0] and not any(with_img[2:]), with_img
    _shot(page, "04_route")

    # Swipe to the next instruction: its photo loads, the distance left shrinks.
    _swipe_left(page, "#carousel")
    page.wait_for_function("() => document.getElementById('steps').dataset.current === '1'")
    assert _remaining(page) < total
    assert page.get_attribute("#steps li:nth-child(2)", "aria-hidden") == "false"
    page.wait_for_function(
        "() => document.querySelector('#steps li:nth-child(2) .photo').dataset.loaded === '1'"
    )
    if n >= 3:
        assert page.locator("#steps li:nth-child(3) img").count() == 1  # prefetched next
    page.wait_for_timeout(300)  # the slide's transition
    _shot(page, "05_swiped_step2")

    # The keyboard: End goes to the last step (arrive), Left goes back one.
    page.focus("#carousel")
    page.keyboard.press("End")
    page.wait_for_function(f"() => document.getElementById('steps').dataset.current === '{n - 1}'")
    assert page.inner_text("#remaining") == "You have arrived."
    assert _remaining(page) == pytest.approx(0.0, abs=0.01)
    page.wait_for_timeout(300)
    _shot(page, "06_arrived")
    page.keyboard.press("ArrowLeft")
    page.wait_for_function(f"() => document.getElementById('steps').dataset.current === '{n - 2}'")
    broken = page.evaluate(
        "() => [...document.querySelectorAll('#steps img')].filter(i => i.complete && "
        "i.naturalWidth === 0).length"
    )
    assert broken == 0

    # I am lost: a second photo relocates and reroutes to the same place.
    _locate(page, small_scene, second, "#lost-photo")
    page.wait_for_function(
        "() => /^Found you again/.test(document.getElementById('status').textContent)",
        timeout=120_000,
    )
    assert _screen(page) == "route" and page.inner_text("#dest-name") == dest["name"]
    start2 = _xz(page.get_attribute("#screen-route", "data-from"))
    assert np.linalg.norm(start2 - np.array(second["position"])[::2]) < 0.5
    assert np.linalg.norm(start2 - start) > 0.1
    assert page.get_attribute("#steps", "data-current") == "0"
    page.wait_for_function("() => document.querySelector('#steps li .photo[data-loaded]')")
    _shot(page, "07_lost_rerouted")

    # Go elsewhere: a new destination, this time the place of another photo.
    page.click("#elsewhere")
    page.wait_for_selector("#screen-here:not([hidden])")
    _shot(page, "08_go_elsewhere")
    page.set_input_files("#dest-photo", str(small_scene / "queries" / first["name"]))
    page.wait_for_function(
        "() => document.body.dataset.screen === 'route' && "
        "document.getElementById('dest-name').textContent === 'the place in your photo'",
        timeout=120_000,
    )
    _wait_idle(page)
    end = _xz(page.get_attribute("#screen-route", "data-to"))
    assert np.linalg.norm(end - np.array(first["position"])[::2]) < 0.6
    page.wait_for_function("() => document.querySelector('#steps li .photo[data-loaded]')")
    _shot(page, "09_photo_destination")

    # Nothing about the user stays in the browser: no cookies or storage, and the service
    # worker caches only the app's own files.
    kept = page.evaluate(
        """async () => {
          const reg = await Promise.race([navigator.serviceWorker.ready,
                                          new Promise(r => setTimeout(() => r(null), 10000))]);
          const urls = [];
          for (const k of await caches.keys())
            for (const req of await (await caches.open(k)).keys()) urls.push(req.url);
          const dbs = indexedDB.databases ? await indexedDB.databases() : [];
          return {sw: reg && reg.scope, cookie: document.cookie, local: localStorage.length,
                  session: sessionStorage.length, dbs: dbs.length, urls};
        }"""
    )
    assert kept["sw"] == f"{svc_stack.base_url}/app/", kept
    assert kept["cookie"] == "" and kept["local"] == 0 and kept["session"] == 0, kept
    assert kept["dbs"] == 0, kept
    assert kept["urls"] and not [u for u in kept["urls"] if "/v1/" in u], kept["urls"]
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()


def test_not_found_photos_get_the_hints(phone_browser, svc_stack, mobile_map, small_scene):
    page = _phone(phone_browser)
    page.goto(f"{svc_stack.base_url}/app/?map={mobile_map['map']}")
    page.wait_for_selector("#places button", state="attached")
    for q in [_queries(small_scene, "outside")[0], _queries(small_scene, "blank")[0]]:
        _locate(page, small_scene, q)
        page.wait_for_selector("#notfound:not([hidden])", timeout=120_000)
        _wait_idle(page)
        text = page.inner_text("#notfound")
        assert "could not find this photo" in text
        for hint in ("textured areas", "single chair", "moved", "steady"):
            assert hint in text, text
        assert _screen(page) == "locate"
        _shot(page, f"10_not_found_{q['variant']}")
        # Hidden here so that the wait above sees the next answer's message, not this one.
        page.evaluate("document.getElementById('notfound').hidden = true")
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()


def test_failed_and_slow_requests_say_so(phone_browser, svc_stack, mobile_map, small_scene):
    q = mobile_map["good"][0]
    base = svc_stack.base_url
    page = _phone(phone_browser)

    page.goto(f"{base}/app/?map=no-such-map")
    page.wait_for_selector("#status[data-kind='error']")
    assert "no map “no-such-map”" in page.inner_text("#status")
    # Nothing to locate against; the maps there are are offered instead.
    assert page.is_hidden("#locate") and page.is_visible("#map")
    page.wait_for_selector(f"#map option[value='{mobile_map['map']}']", state="attached")
    _shot(page, "11_unknown_map")

    # The connection drops while the photo goes up: a clear message and a retry that works.
    page.goto(f"{base}/app/?map={mobile_map['map']}")
    page.wait_for_selector("#places button", state="attached")
    page.route("**/localize", lambda route: route.abort("internetdisconnected"))
    _locate(page, small_scene, q)
    page.wait_for_selector("#status[data-kind='error']")
    assert "Could not reach the server" in page.inner_text("#status")
    _shot(page, "12_connection_lost")
    page.unroute("**/localize")
    page.click("#status button")
    page.wait_for_selector("#screen-here:not([hidden])", timeout=120_000)

    # A slow network (7 s of latency, Chromium's own throttling): the page says it is
    # still working, then shows the answer.
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    cdp.send("Network.emulateNetworkConditions",
             {"offline": False, "latency": 7000, "downloadThroughput": -1, "uploadThroughput": -1})  # fmt: skip
    _locate(page, small_scene, q, "#relocate-photo")
    page.wait_for_function(
        "() => /Still working/.test(document.getElementById('status').textContent)",
        timeout=30_000,
    )
    _shot(page, "13_slow_network")
    _wait_idle(page)
    assert page.get_attribute("#status", "data-kind") is None or page.is_hidden("#status")
    assert _screen(page) == "here"
    cdp.detach()
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()


_CONTRAST_JS = """() => {
  const lum = c => { const v = c.match(/[\\d.]+/g).slice(0, 3).map(x => {
      x = x / 255; return x <= 0.03928 ? x / 12.92 : Math.pow((x + 0.055) / 1.055, 2.4); });
    return 0.2126 * v[0] + 0.7152 * v[1] + 0.0722 * v[2]; };
  const bg = el => { for (; el; el = el.parentElement) { const c = getComputedStyle(el).backgroundColor;
      if (!/rgba\\(.*, 0\\)$/.test(c) && c !== 'transparent') return c; } return 'rgb(255, 255, 255)'; };
  const out = [];
  for (const el of document.querySelectorAll('h1, h2, p, li, button, label, .btn, input, figcaption')) {
    if (!el.offsetParent || !el.textContent.trim()) continue;
    const s = getComputedStyle(el); if (parseFloat(s.opacity) < 1) continue;
    const a = lum(s.color), b = lum(bg(el));
    out.push({t: el.textContent.trim().slice(0, 30), r: (Math.max(a, b) + 0.05) / (Math.min(a, b) + 0.05)});
  }
  return out; }"""

_NAMES_JS = """() => [...document.querySelectorAll('button, input, select, [tabindex="0"]')]
  .filter(el => !el.closest('[hidden]'))
  .map(el => ({id: el.id, name: (el.getAttribute('aria-label') || (el.labels && [...el.labels]
      .map(l => l.textContent).join(' ')) || el.textContent || '').trim()}))"""


def test_accessible_labels_contrast_focus_and_installable(
    phone_browser, svc_stack, mobile_map, small_scene
):
    base = svc_stack.base_url
    page = _phone(phone_browser)
    page.goto(f"{base}/app/?map={mobile_map['map']}")
    page.wait_for_selector("#places button", state="attached")
    # Every control has a name, every text its contrast (WCAG AA: 4.5:1).
    for screen in ("locate", "here", "route"):
        if screen == "here":
            _locate(page, small_scene, mobile_map["good"][0])
            page.wait_for_selector("#screen-here:not([hidden])", timeout=120_000)
            _wait_idle(page)
        if screen == "route":
            page.click(f"#places button[data-poi='{mobile_map['dest']['id']}']")
            page.wait_for_selector("#screen-route:not([hidden])")
            _wait_idle(page)
        unnamed = [c for c in page.evaluate(_NAMES_JS) if not c["name"]]
        assert unnamed == [], (screen, unnamed)
        low = [c for c in page.evaluate(_CONTRAST_JS) if c["r"] < 4.5]
        assert low == [], (screen, low)
        # The new screen's heading has the focus, so a screen reader announces it.
        assert page.evaluate("document.activeElement.id") == f"h-{screen}"
    # Focus order on the route screen: instructions, back/next, I am lost, Go elsewhere.
    order = []
    for _ in range(6):
        page.keyboard.press("Tab")
        order.append(page.evaluate("document.activeElement.id"))
    want = ["carousel", "next", "lost-photo", "elsewhere"]  # "Back" is disabled on step 1
    assert [i for i in order if i in want][: len(want)] == want, order

    # Installable: a manifest with the icons Chrome asks for, served with its type.
    r = httpx.get(f"{base}/app/manifest.webmanifest", timeout=10)
    assert r.headers["content-type"].startswith("application/manifest+json")
    man = r.json()
    assert man["display"] == "standalone" and man["start_url"]
    sizes = {i["sizes"] for i in man["icons"]}
    assert {"192x192", "512x512"} <= sizes
    for icon in man["icons"]:
        assert httpx.get(f"{base}/app/{icon['src']}", timeout=10).status_code == 200
    assert httpx.get(f"{base}/app/sw.js", timeout=10).headers["cache-control"] == "no-cache"
    page.context.close()

    # A larger phone shows the same screens without sideways scrolling.
    ctx = phone_browser.new_context(viewport={"width": 412, "height": 915},
                                    device_scale_factor=2, is_mobile=True, has_touch=True)  # fmt: skip
    page = ctx.new_page()
    page.goto(f"{base}/app/?map={mobile_map['map']}")
    page.wait_for_selector("#places button", state="attached")
    assert page.evaluate("document.documentElement.scrollWidth") <= 412
    page.screenshot(path=SHOTS / "14_start_412x915.png", full_page=True)
    ctx.close()


def test_an_api_key_comes_with_the_link(phone_browser, svc_stack, mobile_map, small_scene):
    """Services that need an API key (INDOORNAV_API_KEY): the page sends the key its link
    carries (/app/?map=...#key=...) and locates; without it, it says what is missing."""
    import subprocess
    import sys

    from conftest import ROOT, free_port, stop_proc, wait_port

    key = "mobile-test-api-key-0001"
    port = free_port()
    log = open(svc_stack.logs["gateway"].with_name("gateway-key.log"), "wb")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "services.gateway:app", "--host", "127.0.0.1",
         "--port", str(port)],
        cwd=ROOT, env={**svc_stack.env, "INDOORNAV_API_KEY": key}, stdout=log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        wait_port(port, proc, "gateway with an API key")
        base, m = f"http://127.0.0.1:{port}", mobile_map["map"]
        page = _phone(phone_browser)
        page.goto(f"{base}/app/?map={m}")
        page.wait_for_selector("#status[data-kind='error']")
        assert "needs a key" in page.inner_text("#status")
        page.close()

        page = _phone(phone_browser)
        sent: list[str | None] = []
        page.on("request", lambda r: sent.append(r.headers.get("x-api-key"))
                if "/v1/" in r.url else None)  # fmt: skip
        page.goto(f"{base}/app/?map={m}#key={key}")
        dest = mobile_map["dest"]
        page.wait_for_selector(f"#places button[data-poi='{dest['id']}']", state="attached")
        _locate(page, small_scene, mobile_map["good"][0])
        page.wait_for_selector("#screen-here:not([hidden])", timeout=120_000)
        _wait_idle(page)
        assert sent and all(h == key for h in sent), sent
        assert page.evaluate("localStorage.length + sessionStorage.length") == 0
        assert not page.errors
        page.close()
    finally:
        stop_proc(proc, timeout=30)
        log.close()


def _canvas_rgb(page, canvas: str, pts: list[list[float]]) -> list[list[int]]:
    """The canvas's pixels at plan points [x, z], placed by the minimap's own data-view."""
    return page.evaluate(
        """([id, pts]) => { const c = document.getElementById(id);
             const [ox, oz, s, xmin, zmin] = c.dataset.view.split(',').map(Number);
             const k = c.width / c.clientWidth, g = c.getContext('2d');
             return pts.map(([x, z]) => Array.from(g.getImageData(
               Math.floor((ox + (x - xmin) * s) * k), Math.floor((oz + (z - zmin) * s) * k),
               1, 1).data)); }""",
        [canvas, pts],
    )


def test_minimap_draws_the_never_seen_area(
    phone_browser, svc_stack, svc_unknown_map, mobile_map, small_scene
):
    """A floor plan with an `unknown` area (never seen by a camera): both minimaps fill it
    hatched grey-blue, unlike the outside, the floor and the obstacles, and the route keeps
    out of it."""
    base, m, unknown = svc_stack.base_url, svc_unknown_map["map"], svc_unknown_map["unknown"]
    walkable = [shape(f["geometry"]) for f in svc_unknown_map["floorplan"]["features"]
                if f["properties"]["kind"] == "walkable"][0]  # fmt: skip
    free = walkable.buffer(-0.4)
    spot = max(getattr(free, "geoms", [free]), key=lambda g: g.area).representative_point()
    poi = {"id": "u-desk", "name": "Help desk", "position": [spot.x, 0.0, spot.y]}
    r = httpx.post(f"{base}/v1/maps/{m}/pois", json=poi, timeout=30,
                   headers=svc_stack.operator_headers)  # fmt: skip
    assert r.status_code == 201, r.text

    inner = unknown.buffer(-0.15)
    x0, z0, x1, z1 = inner.bounds
    pts = [[float(x), float(z)] for x in np.arange(x0, x1, 0.05) for z in np.arange(z0, z1, 0.05)
           if inner.contains(Point(x, z))]  # fmt: skip
    assert len(pts) > 100
    fill, hatch = np.array([0xB4, 0xC0, 0xD2]), np.array([0x6F, 0x7F, 0x9B])  # minimap.ts

    def check(canvas: str) -> None:
        drawn = page.get_attribute(f"#{canvas}", "data-drawn") or ""
        assert "unknown" in drawn and "plan" in drawn, drawn
        rgb = np.array(_canvas_rgb(page, canvas, pts))[:, :3].astype(int)
        # Grey-blue, blue well above red: not the light grey outside (#d9dde3), the floor
        # or the brown obstacles.
        assert np.mean(rgb[:, 2] - rgb[:, 0] >= 20) > 0.8, rgb[:20].tolist()
        near_fill = np.abs(rgb - fill).max(axis=1) <= 12
        near_hatch = np.abs(rgb - hatch).max(axis=1) <= 20
        assert near_fill.mean() > 0.3 and near_hatch.mean() > 0.05, (near_fill.mean(),
                                                                     near_hatch.mean())  # fmt: skip

    page = _phone(phone_browser)
    page.goto(f"{base}/app/?map={m}")
    page.wait_for_selector(f"#places button[data-poi='{poi['id']}']", state="attached")
    _locate(page, small_scene, mobile_map["good"][0])
    page.wait_for_selector("#screen-here:not([hidden])", timeout=120_000)
    _wait_idle(page)
    check("minimap-here")
    _shot(page, "20_unknown_located")

    page.click(f"#places button[data-poi='{poi['id']}']")
    page.wait_for_selector("#screen-route:not([hidden])")
    _wait_idle(page)
    assert "path" in (page.get_attribute("#minimap-route", "data-drawn") or "")
    check("minimap-route")
    page.locator("#minimap-route").screenshot(path=SHOTS / "21_unknown_route_minimap.png")
    _shot(page, "21_unknown_route")
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()

    # The same route over HTTP: it never enters the never-seen area.
    here = mobile_map["good"][0]["located"]
    body = {"from": {"position": here}, "to": {"poi": poi["id"]}}
    path = httpx.post(f"{base}/v1/maps/{m}/route", json=body, timeout=60).json()["path"]
    line = LineString([(p[0], p[2]) for p in path])
    assert line.intersection(unknown).length < 1e-6
