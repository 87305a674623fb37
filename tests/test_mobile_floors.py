"""The mobile web client on a map of two floors (issue 19, item 6), in headless Chromium at
a phone's size against the real services: the floor switcher ("Floor 0", "Floor 1") and
"You are on floor N", each minimap drawing one floor's plan and the route's leg on it, the
stairs step labelled, swiping past it showing the floor upstairs, and "Avoid stairs" with
the service's reason when no step-free route exists. A one-floor map shows none of it.

The map: the small map's bundle published again as "floors-mobile" with the two-floor
navigation of tests/test_levels_navigation.py (a cloud sampled from two rooms, one above
the other) in place of its own. Its photos do not localise on that navigation, so the page
is opened "located" by its `?from=x,y,z&level=k` hook (web/src/main.ts, startFromLink).
Screenshots go to tests/artifacts/mobile/floors_*.png."""

from __future__ import annotations

import json
import shutil

import httpx
import numpy as np
import pytest
from shapely.geometry import shape
from test_levels_navigation import STOREY, _cloud
from test_mobile import (  # noqa: F401  (phone_browser: the fixture)
    SHOTS,
    _canvas_rgb,
    _phone,
    _screen,
    _shot,
    _swipe_left,
    _wait_idle,
    phone_browser,
)

pytestmark = pytest.mark.slow

MAP = "floors-mobile"
START, GOAL = [1.0, 0.0, 1.0], [2.0, STOREY, 6.0]  # floor 0's south-west, floor 1's north-west
SHELF_AT, TABLE_AT = [3.25, 3.5], [6.7, 3.5]  # the shelf is on floor 0, the table on floor 1
BROWN, FLOOR = np.array([0x8A, 0x83, 0x7B]), np.array([0xFB, 0xFA, 0xF6])  # minimap.ts


@pytest.fixture(scope="module")
def floors_map(svc_stack, svc_built_map, tmp_path_factory) -> dict:
    from contracts import mapstore
    from pipeline.navigation.build import build_navigation

    out = tmp_path_factory.mktemp("floors-nav")
    points, cams = _cloud()
    build_navigation(out, points=points, camera_centers=cams)
    store = svc_stack.store()
    bundle = tmp_path_factory.mktemp("floors-bundle") / "bundle"
    mapstore.fetch(store, svc_built_map["map_id"], None, bundle)
    shutil.rmtree(bundle / "nav")
    shutil.copytree(out / "nav", bundle / "nav")
    mapstore.publish(store, MAP, bundle)
    poi = {"id": "f-reading", "name": "Reading room", "position": GOAL}
    r = httpx.post(f"{svc_stack.base_url}/v1/maps/{MAP}/pois", json=poi, timeout=30,
                   headers=svc_stack.operator_headers)  # fmt: skip
    assert r.status_code == 201, r.text
    plan = httpx.get(f"{svc_stack.base_url}/v1/maps/{MAP}/floorplan.geojson", timeout=60).json()
    assert {f["properties"]["level"] for f in plan["features"]} == {0, 1}
    return {"map": MAP, "poi": poi, "plan": plan}


def _floors(page, where: str) -> list[str]:
    return page.locator(f"#floors-{where} button").all_inner_texts()


def _pressed(page, where: str) -> str:
    return page.inner_text(f"#floors-{where} button[aria-pressed='true']")


def _rgb(page, canvas: str, pts) -> np.ndarray:
    return np.array(_canvas_rgb(page, canvas, [list(map(float, p)) for p in pts]))[:, :3].astype(
        int
    )


def _near(rgb: np.ndarray, colour: np.ndarray, tol: int = 10) -> bool:
    return bool(np.abs(rgb - colour).max() <= tol)


def _pixels(page, canvas: str) -> str:
    return page.evaluate(f"document.getElementById('{canvas}').toDataURL()")


def _on_route_line(route: dict, level: int) -> list[float]:
    """The middle of the longest segment of the route's leg on `level` (path y: its floor)."""
    ys = sorted({round(i["position"][1], 2) for i in route["instructions"]})
    y = ys[level]
    leg = [p for p in route["path"] if abs(p[1] - y) < 0.5]
    a, b = max(
        zip(leg, leg[1:], strict=False),
        key=lambda s: np.hypot(s[1][0] - s[0][0], s[1][2] - s[0][2]),
    )
    return [(a[0] + b[0]) / 2, (a[2] + b[2]) / 2]


def test_floor_switcher_stairs_step_and_avoid_stairs(phone_browser, svc_stack, floors_map):  # noqa: F811
    base = svc_stack.base_url
    page = _phone(phone_browser)
    x, y, z = START
    page.goto(f"{base}/app/?map={MAP}&from={x},{y},{z}&level=0")
    page.wait_for_selector("#screen-here:not([hidden])")
    _wait_idle(page)

    # You are here, on floor 0: the switcher offers both floors, floor 0 shown and marked.
    assert _floors(page, "here") == ["Floor 0", "Floor 1"]
    assert _pressed(page, "here") == "Floor 0"
    assert page.get_attribute("#floors-here button[data-level='0']", "aria-current") == "location"
    assert page.inner_text("#floor-here") == "You are on floor 0"
    assert page.get_attribute("#minimap-here", "data-level") == "0"
    assert "me" in page.get_attribute("#minimap-here", "data-drawn")
    assert page.is_visible("#avoid-pick")
    shelf0, table0 = _rgb(page, "minimap-here", [SHELF_AT, TABLE_AT])
    assert _near(shelf0, BROWN) and _near(table0, FLOOR), (shelf0, table0)
    px0 = _pixels(page, "minimap-here")
    assert page.evaluate("document.documentElement.scrollWidth") <= 360
    _shot(page, "floors_01_here_floor0")

    # Floor 1 on the switcher: its plan (the table, no shelf), without the blue dot.
    page.click("#floors-here button[data-level='1']")
    page.wait_for_function("() => document.getElementById('minimap-here').dataset.level === '1'")
    assert _pressed(page, "here") == "Floor 1"
    assert page.inner_text("#floor-here") == "You are on floor 0 · showing floor 1"
    assert "me" not in page.get_attribute("#minimap-here", "data-drawn")
    shelf1, table1 = _rgb(page, "minimap-here", [SHELF_AT, TABLE_AT])
    assert _near(shelf1, FLOOR) and _near(table1, BROWN), (shelf1, table1)
    assert _pixels(page, "minimap-here") != px0
    _shot(page, "floors_02_here_floor1")

    # The place upstairs says which floor it is on, not a distance through the ceiling.
    place = f"#places button[data-poi='{floors_map['poi']['id']}']"
    assert page.inner_text(f"{place} .dist") == "on floor 1"

    # The route to a place upstairs: step 1 on floor 0, then the stairs, then floor 1.
    with page.expect_response("**/route") as resp:
        page.click(f"#places button[data-poi='{floors_map['poi']['id']}']")
    route = resp.value.json()
    assert "avoid" not in json.loads(resp.value.request.post_data)  # not asked for
    page.wait_for_selector("#screen-route:not([hidden])")
    _wait_idle(page)
    levels = [i.get("level", 0) for i in route["instructions"]]
    acts = [i["action"] for i in route["instructions"]]
    k = acts.index("stairs_up")
    assert levels[: k + 1] == [0] * (k + 1) and set(levels[k + 1 :]) == {1}, (levels, acts)
    assert page.is_hidden("#avoid-note")
    assert _floors(page, "route") == ["Floor 0", "Floor 1"]
    assert _pressed(page, "route") == "Floor 0"
    assert page.inner_text("#floor-route") == "You are on floor 0"
    assert page.get_attribute("#minimap-route", "data-level") == "0"
    assert "path" in page.get_attribute("#minimap-route", "data-drawn")
    leg0, leg1 = _on_route_line(route, 0), _on_route_line(route, 1)
    on0 = _rgb(page, "minimap-route", [leg0, leg1])
    assert _near(on0[0], np.array([0x0B, 0x4F, 0x9C]), 25), on0  # floor 0's leg, in blue
    assert not _near(on0[1], np.array([0x0B, 0x4F, 0x9C]), 60), on0  # not floor 1's
    route_px0 = _pixels(page, "minimap-route")
    page.wait_for_timeout(300)
    _shot(page, "floors_03_route_floor0")

    # Swipe to the stairs: labelled, and the map still shows floor 0 (their foot is here).
    for i in range(1, k + 1):
        _swipe_left(page, "#carousel")
        page.wait_for_function(f"() => document.getElementById('steps').dataset.current === '{i}'")
    stairs = page.locator(f"#steps li:nth-child({k + 1})")
    assert stairs.get_attribute("data-action") == "stairs_up"
    badge = stairs.locator(".change").inner_text()
    assert badge.startswith("⬆ Stairs") and "to floor 1" in badge, badge
    assert "Take the stairs up to floor 1" in stairs.locator(".text").inner_text()
    assert page.locator("#steps .change").count() == 1  # only the change of floor has one
    assert page.get_attribute("#minimap-route", "data-level") == "0"
    page.wait_for_timeout(300)
    _shot(page, "floors_04_stairs_step")

    # Past the stairs: floor 1 is shown and is where you are; its leg drawn, not floor 0's.
    _swipe_left(page, "#carousel")
    page.wait_for_function(f"() => document.getElementById('steps').dataset.current === '{k + 1}'")
    page.wait_for_function("() => document.getElementById('minimap-route').dataset.level === '1'")
    assert _pressed(page, "route") == "Floor 1"
    assert page.inner_text("#floor-route") == "You are on floor 1"
    assert page.get_attribute("#floors-route button[data-level='1']", "aria-current") == "location"
    on1 = _rgb(page, "minimap-route", [leg0, leg1, SHELF_AT, TABLE_AT])
    assert _near(on1[1], np.array([0x0B, 0x4F, 0x9C]), 25), on1
    assert not _near(on1[0], np.array([0x0B, 0x4F, 0x9C]), 60), on1
    assert _near(on1[2], FLOOR) and _near(on1[3], BROWN), on1
    assert _pixels(page, "minimap-route") != route_px0
    page.wait_for_timeout(300)
    _shot(page, "floors_05_past_the_stairs_floor1")
    # The switcher looks back downstairs without moving the step.
    page.click("#floors-route button[data-level='0']")
    page.wait_for_function("() => document.getElementById('minimap-route').dataset.level === '0'")
    assert page.inner_text("#floor-route") == "You are on floor 1 · showing floor 0"
    assert page.get_attribute("#steps", "data-current") == str(k + 1)

    # Avoid stairs: asked for, and honestly refused (only stairs connect these floors).
    page.click("#elsewhere")
    page.wait_for_selector("#screen-here:not([hidden])")
    page.check("#avoid-stairs")
    with page.expect_response("**/route") as resp:
        page.click(f"#places button[data-poi='{floors_map['poi']['id']}']")
    assert json.loads(resp.value.request.post_data)["avoid"] == ["stairs"]
    assert resp.value.json()["avoid_failed"] is True
    page.wait_for_selector("#screen-route:not([hidden])")
    _wait_idle(page)
    note = page.inner_text("#avoid-note")
    assert "no route avoids the stairs" in note and "takes the stairs" in note, note
    assert _screen(page) == "route"
    page.wait_for_timeout(300)
    _shot(page, "floors_06_avoid_stairs_failed")
    page.locator("#minimap-route").screenshot(path=SHOTS / "floors_07_route_minimap_floor0.png")
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()


def test_a_one_floor_map_shows_no_floor_controls(phone_browser, svc_stack, svc_built_map):  # noqa: F811
    """The small map (one floor): no switcher, no floor text, no "Avoid stairs", and the
    route request as before (no `avoid`)."""
    base, m = svc_stack.base_url, svc_built_map["map_id"]
    plan = httpx.get(f"{base}/v1/maps/{m}/floorplan.geojson", timeout=60).json()
    assert {f["properties"].get("level", 0) for f in plan["features"]} == {0}
    walk = [
        shape(f["geometry"]) for f in plan["features"] if f["properties"]["kind"] == "walkable"
    ][0]
    free = walk.buffer(-0.4)
    p = max(getattr(free, "geoms", [free]), key=lambda g: g.area).representative_point()
    page = _phone(phone_browser)
    page.goto(f"{base}/app/?map={m}&from={p.x},1.5,{p.y}")
    page.wait_for_selector("#screen-here:not([hidden])")
    _wait_idle(page)
    for sel in ("#floors-here", "#floor-here", "#avoid-pick", "#floors-route", "#floor-route"):
        assert page.is_hidden(sel), sel
    assert page.locator("#floors-here button").count() == 0
    assert page.get_attribute("#minimap-here", "data-level") is None
    assert "me" in page.get_attribute("#minimap-here", "data-drawn")
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()
