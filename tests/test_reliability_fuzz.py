"""Fuzzing the three endpoints that take a client's data (issue 9), with hypothesis:
photo-set uploads, /localize and /route, over 1000 generated requests in all. Whatever
comes, the answer is never a 5xx, a refusal always says why (`detail`), and what is
accepted is sound (stored photos are readable, answers are finite).

- upload: the gateway in this process (local store, real Redis, a queue no worker reads,
  so accepted sets stay queued instead of occupying the shared worker);
- localize and route: over HTTP against the shared stack (svc_stack) and the map of the
  small scene it built (svc_built_map), so the localiser and the navigation answer too.

Derandomised with fixed example counts, so CI runs the same requests every time; the
counts go to tests/artifacts/fuzz_counts.json.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from urllib.parse import quote

import badphotos as bp
import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contracts.settings import DEV_UPLOAD_TOKEN
from pipeline.imagecheck import inspect_photo

ARTIFACTS = Path(__file__).parent / "artifacts"
COUNTS: dict[str, int] = {}

UPLOADS, LOCALIZES, ROUTES = 400, 300, 400

FUZZ = dict(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _count(name: str) -> None:
    COUNTS[name] = COUNTS.get(name, 0) + 1


def _record() -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / "fuzz_counts.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    old.update({k: {"requests": n, "statuses": STATUSES.get(k, {})} for k, n in COUNTS.items()})
    path.write_text(json.dumps(old, indent=1, sort_keys=True))


# --- bytes of a "photo" -----------------------------------------------------------------

_GOOD = [bp.jpeg(64, 48, 1), bp.jpeg(320, 240, 2), bp.png(40, 30, 3), bp.jpeg(17, 300, 4),
         bp.png(200, 150, 5), bp.jpeg(640, 480, 6)]  # fmt: skip
_BAD = [b"", b"hello", bp.gif(), bp.png_header_only(30000, 30000), bp.garbage_exif(5),
        bp.absurd_exif(), bp.jpeg(8, 8), b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n"]  # fmt: skip


@st.composite
def photo_bytes(draw, real: list[bytes] | None = None) -> bytes:
    kind = draw(st.sampled_from(["good"] * 4 + ["bad", "truncated", "flipped", "random",
                                 "magic", "bomb"] + ["real"] * (3 if real else 0)))  # fmt: skip
    pool = real if (kind == "real" and real) else _GOOD
    if kind == "good":
        return draw(st.sampled_from(_GOOD))
    if kind == "bad":
        return draw(st.sampled_from(_BAD))
    if kind == "real":
        return draw(st.sampled_from(pool))
    if kind == "bomb":
        return bp.png_bomb()
    base = draw(st.sampled_from(pool + _GOOD))
    if kind == "truncated":
        return base[: draw(st.integers(0, len(base)))]
    if kind == "flipped":
        data = bytearray(base)
        for i in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=20)):
            data[i] ^= draw(st.integers(1, 255))
        return bytes(data)
    if kind == "magic":
        head = draw(st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xe1"]))
        return head + draw(st.binary(max_size=2000))
    return draw(st.binary(max_size=3000))


_NAMES = ["a.jpg", "b.JPEG", "c.png", "../../x.jpg", "..\\y.jpg", "/abs.jpg", ".h.jpg",
          "no-suffix", "a.gif", "x" * 300 + ".jpg", "photo\u202egpj.exe.jpg", "café.jpg",
          "a b.jpg", "a%2e%2e%2fb.jpg", ""]  # fmt: skip
_TYPES = ["image/jpeg"] * 6 + ["image/png", "application/octet-stream", "text/plain", "",
          "image/jpeg; charset=binary", "multipart/mixed", "image/gif"]  # fmt: skip
file_names = st.one_of(
    st.integers(0, 9999).map(lambda i: f"{i:04d}.jpg"),
    st.integers(0, 9999).map(lambda i: f"{i:04d}.jpg"),
    st.sampled_from(_NAMES),
    st.tuples(st.text(max_size=40), st.sampled_from(["", ".jpg", ".png"])).map("".join),
)


def _raw_multipart(draw) -> tuple[bytes, str]:
    """A multipart body built by hand, to reach the parser with what clients do not send
    (NUL and CR/LF in names, missing names, broken boundaries)."""
    boundary = draw(st.sampled_from(["b0undary", "x", "----", "a" * 70]))
    parts = []
    for _ in range(draw(st.integers(0, 3))):
        name = draw(st.sampled_from([b"photos", b"gcp", b"mode", b"", b"photos\x00"]))
        fname = draw(st.sampled_from([b'; filename="a.jpg"', b'; filename="a\x00b.jpg"',
                                      b'; filename="a\r\nb.jpg"', b"; filename=", b""]))  # fmt: skip
        body = draw(photo_bytes())
        parts.append(b"--" + boundary.encode() + b'\r\nContent-Disposition: form-data; name="'
                     + name + b'"' + fname + b"\r\nContent-Type: image/jpeg\r\n\r\n" + body + b"\r\n")  # fmt: skip
    end = draw(
        st.sampled_from([b"--" + boundary.encode() + b"--\r\n", b"", b"--" + boundary.encode()])
    )
    ctype = draw(st.sampled_from([f"multipart/form-data; boundary={boundary}",
                                  "multipart/form-data", "multipart/form-data; boundary="]))  # fmt: skip
    return b"".join(parts) + end, ctype


STATUSES: dict[str, dict[str, int]] = {}


def _check_refusal(r: httpx.Response, name: str) -> None:
    by = STATUSES.setdefault(name, {})
    by[str(r.status_code)] = by.get(str(r.status_code), 0) + 1
    assert r.status_code < 500, (r.status_code, r.text[:500])
    if r.status_code >= 400:
        detail = r.json()["detail"]
        assert detail, r.text


# --- upload -----------------------------------------------------------------------------


def test_fuzz_upload(inproc_app, tmp_path):
    store_root = tmp_path / "home"
    gcps = [None, b"image,x,y,z\na.jpg,1,2,3\n", b"image,x,y,z\na.jpg,nan,2,3\n", b"\x00\xff",
            b"image,x,y,z\n" + b"a.jpg,1,2\n" * 3, b""]  # fmt: skip
    up = {"Authorization": f"Bearer {DEV_UPLOAD_TOKEN}"}

    with inproc_app(raise_errors=False) as c:

        @settings(max_examples=UPLOADS, **FUZZ)
        @given(data=st.data())
        def run(data):
            _count("upload")
            draw = data.draw
            map_id = draw(
                st.one_of(st.sampled_from(["m", "lib-2", "a.b"] * 3), st.text(max_size=20))
            )
            url = f"/v1/maps/{quote(map_id, safe='') or 'x'}/photosets"
            headers = draw(st.sampled_from([up] * 8 + [{}, {"Authorization": "Bearer nope"}]))
            if draw(st.integers(0, 9)) == 0:
                body, ctype = _raw_multipart(draw)
                r = c.post(url, content=body, headers={**headers, "Content-Type": ctype})
                _check_refusal(r, "upload")
                return
            files = []
            for i in range(draw(st.integers(0, 5))):
                name = draw(file_names)
                if draw(st.integers(0, 4)):  # mostly distinct names (a repeat refuses the set)
                    name = f"{i}-{name}" if "/" not in name and "\\" not in name else name
                files.append(("photos", (name, draw(photo_bytes()),
                                         draw(st.sampled_from(_TYPES)))))  # fmt: skip
            gcp = draw(st.sampled_from([None] * 6 + gcps))
            if gcp is not None:
                files.append(("gcp", ("gcp.csv", gcp, "text/csv")))
            mode = draw(st.sampled_from(["build"] * 6 + ["grow", "delete", ""]))
            form = {"mode": mode} if draw(st.booleans()) or not files else {}
            r = c.post(url, files=files or None, data=form, headers=headers)
            _check_refusal(r, "upload")
            if r.status_code == 202:
                body = r.json()
                prefix = store_root / "maps" / body["map_id"] / "photos" / body["photoset_id"]
                stored = sorted(prefix.iterdir())
                assert len(stored) == body["photos"] >= 1
                for p in stored:
                    inspect_photo(p.read_bytes(), max_pixels=60_000_000)  # readable, or raises
                    assert p.resolve().is_relative_to(store_root.resolve())

        run()
    assert COUNTS["upload"] >= UPLOADS
    _record()


# --- localize and route against a real map ------------------------------------------------


@pytest.fixture(scope="module")
def fuzz_map(svc_stack, svc_built_map, small_scene) -> dict:
    base = svc_stack.base_url
    m = svc_built_map["map_id"]
    fp = httpx.get(f"{base}/v1/maps/{m}/floorplan.geojson", timeout=60).json()
    xs, zs = [], []
    for f in fp["features"]:
        if f["properties"]["kind"] == "boundary":
            for ring in (f["geometry"]["coordinates"] if f["geometry"]["type"] == "Polygon"
                         else [p[0] for p in f["geometry"]["coordinates"]]):  # fmt: skip
                xs += [p[0] for p in ring]
                zs += [p[1] for p in ring]
    queries = json.loads((small_scene / "ground_truth" / "queries.json").read_text())
    real = [(small_scene / "queries" / q["name"]).read_bytes() for q in queries[:6]]
    from shapely.geometry import shape

    walkable = [shape(f["geometry"]) for f in fp["features"]
                if f["properties"]["kind"] == "walkable"][0]  # fmt: skip
    goal = walkable.buffer(-0.3).representative_point()
    poi = {"id": "fuzz-goal", "name": "Fuzz goal", "position": [goal.x, 0.0, goal.y]}
    r = httpx.post(f"{base}/v1/maps/{m}/pois", json=poi, headers=svc_stack.operator_headers,
                   timeout=60)  # fmt: skip
    assert r.status_code == 201, r.text
    pois = [p["id"] for p in httpx.get(f"{base}/v1/maps/{m}/pois", timeout=60).json()["pois"]]
    return {"map": m, "base": base, "box": (min(xs), max(xs), min(zs), max(zs)), "real": real,
            "pois": pois}  # fmt: skip


@pytest.mark.slow
def test_fuzz_localize(fuzz_map):
    m, real = fuzz_map["map"], fuzz_map["real"]
    with httpx.Client(base_url=fuzz_map["base"], timeout=180) as c:

        @settings(max_examples=LOCALIZES, **FUZZ)
        @given(data=st.data())
        def run(data):
            _count("localize")
            draw = data.draw
            map_id = draw(st.sampled_from([m, m, m, m, "nope", "..", "a" * 80]))
            if draw(st.integers(0, 9)) == 0:
                body, ctype = _raw_multipart(draw)
                r = c.post(f"/v1/maps/{quote(map_id, safe='')}/localize", content=body,
                           headers={"Content-Type": ctype})  # fmt: skip
                _check_refusal(r, "localize")
                return
            image = draw(photo_bytes(real))
            files = {draw(st.sampled_from(["image"] * 6 + ["photo"])): (
                draw(file_names), image, draw(st.sampled_from(_TYPES)))}  # fmt: skip
            r = c.post(f"/v1/maps/{quote(map_id, safe='')}/localize", files=files)
            _check_refusal(r, "localize")
            if r.status_code == 200:
                a = r.json()
                assert isinstance(a["found"], bool)
                if a["found"]:
                    assert len(a["position"]) == 3 and all(map(math.isfinite, a["position"]))
                    assert -180 <= a["heading_deg"] < 180 and a["inliers"] > 0
                else:
                    assert a["reason"]

        run()
    assert COUNTS["localize"] >= LOCALIZES
    _record()


def _coord(lo: float, hi: float):
    inside = st.floats(lo - 1, hi + 1, allow_nan=False)  # in and around the room
    return st.one_of(
        inside,
        inside,
        inside,
        inside,
        st.floats(-1e6, 1e6, allow_nan=False),  # far outside, still valid
        st.floats(allow_nan=True, allow_infinity=True),  # refused: out of range or not finite
        st.integers(-(10**20), 10**20),
    )


@pytest.mark.slow
def test_fuzz_route(fuzz_map):
    m = fuzz_map["map"]
    x0, x1, z0, z1 = fuzz_map["box"]
    height = st.one_of(st.just(0.0), st.just(1.5), _coord(-1, 3))
    point = st.tuples(_coord(x0, x1), height, _coord(z0, z1))
    pois = st.sampled_from(fuzz_map["pois"] or ["none"])
    end = st.one_of(
        st.builds(lambda p: {"position": list(p)}, point),
        st.builds(lambda p: {"position": list(p)}, point),
        st.builds(lambda p: {"position": list(p)}, point),
        st.builds(lambda s: {"poi": s}, pois),
        st.builds(lambda s: {"poi": s}, st.text(max_size=30)),
        st.just({"position": [1, 2]}),
        st.just({"position": [0, 0, 0], "poi": "x"}),
        st.just({}),
        st.just([]),
    )
    raw = st.sampled_from([
        b'{"from": {"position": [NaN, 0, 0]}, "to": {"position": [0, 0, 0]}}',
        b'{"from": {"position": [1e999, 0, 0]}, "to": {"position": [0, 0, 0]}}',
        b'{"from": {"position": [-Infinity, 0, 0]}, "to": {"position": [0, 0, 0]}}',
        b'{"from": ', b"", b"null", b"[]", b'"x"', b'{"from": {"position": [1,0,1]}}' * 3,
        b'{"from": {"position": [0, 0, 0]}, "to": {"position": [0, 0, 0]}, "from": 1}',
        b'{"a": ' * 5000 + b"1" + b"}" * 5000,
    ])  # fmt: skip
    room = st.tuples(
        st.floats(x0 - 0.5, x1 + 0.5), st.sampled_from([0.0, 0.0, 1.5, -0.3, 2.5]),
        st.floats(z0 - 0.5, z1 + 0.5),
    ).map(lambda p: {"position": list(p)})  # fmt: skip
    valid_end = st.one_of(room, room, room, st.builds(lambda s: {"poi": s}, pois))
    with httpx.Client(base_url=fuzz_map["base"], timeout=60) as c:

        @settings(max_examples=ROUTES, **FUZZ)
        @given(data=st.data())
        def run(data):
            _count("route")
            draw = data.draw
            kind = draw(st.sampled_from(["valid"] * 6 + ["wild"] * 3 + ["raw"]))
            map_id = m if kind == "valid" else draw(st.sampled_from([m, m, "nope", "a..b"]))
            url = f"/v1/maps/{map_id}/route"
            if kind == "raw":
                r = c.post(url, content=draw(raw), headers={"Content-Type": "application/json"})
                _check_refusal(r, "route")
                return
            if kind == "valid":
                body = {"from": draw(valid_end), "to": draw(valid_end)}
                if draw(st.booleans()):
                    body["heading_deg"] = draw(st.floats(-1000, 1000))
            else:
                body = {"from": draw(end), "to": draw(end)}
                if draw(st.booleans()):
                    body["heading_deg"] = draw(
                        st.one_of(st.floats(), st.integers(), st.text(max_size=3))
                    )
                if draw(st.integers(0, 4)) == 0:
                    body[draw(st.text(max_size=5))] = 1
            r = c.post(url, content=json.dumps(body).encode(),
                       headers={"Content-Type": "application/json"})  # fmt: skip
            _check_refusal(r, "route")
            if r.status_code == 200:
                a = r.json()
                assert a["length_m"] >= 0 and math.isfinite(a["length_m"])
                assert all(math.isfinite(v) for p in a["path"] for v in p)
                assert a["instructions"] and a["instructions"][-1]["action"] == "arrive"

        run()
    assert COUNTS["route"] >= ROUTES
    _record()
