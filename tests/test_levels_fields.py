"""The level fields of the HTTP API on maps of one storey (issue 19; docs/navigation.md,
"Floors"): what a client may send (`avoid`) and the route ids that carry it, and the
level a localised position is given. No service or rendered scene is needed."""

from __future__ import annotations

import base64
import hashlib
import hmac
import struct

import pytest
from pydantic import ValidationError

from contracts.schemas import AVOIDABLE, RouteCreate
from contracts.settings import Settings
from pipeline.geometry import level_of
from pipeline.navigation.service import AVOIDABLE as NAV_AVOIDABLE
from services.route.app import RouteId

SETTINGS = Settings(operator_token="a-test-operator-token-that-is-long-enough")
ENDS = {"from": {"position": [1, 0, 2]}, "to": {"poi": "desk"}}


def test_a_route_request_may_avoid_the_stairs_and_nothing_unknown():
    assert AVOIDABLE == NAV_AVOIDABLE == ("stairs",)
    assert RouteCreate.model_validate(ENDS).avoid == []
    assert RouteCreate.model_validate({**ENDS, "avoid": ["stairs"]}).avoid == ["stairs"]
    for bad in (["lifts"], "stairs", ["stairs"] * 5):
        with pytest.raises(ValidationError):
            RouteCreate.model_validate({**ENDS, "avoid": bad})


def test_route_ids_carry_what_was_avoided():
    for avoid in ((), ("stairs",)):
        rid = RouteId("0003", (1.0, 0.0, 2.0), (4.5, 0.0, -1.25), 90.0, avoid)
        assert RouteId.decode(rid.encode("m", SETTINGS), "m", SETTINGS) == rid
        rid = RouteId("0003", (1.0, 0.0, 2.0), (4.5, 0.0, -1.25), None, avoid)
        assert RouteId.decode(rid.encode("m", SETTINGS), "m", SETTINGS) == rid
    a = RouteId("0003", (1.0, 0.0, 2.0), (4.5, 0.0, -1.25), None).encode("m", SETTINGS)
    b = RouteId("0003", (1.0, 0.0, 2.0), (4.5, 0.0, -1.25), None, ("stairs",))
    assert a != b.encode("m", SETTINGS)  # the images of the two routes may differ


def test_an_id_given_before_the_avoid_flags_still_decodes():
    """Format 1 (no flags byte): the URLs in answers given before the change."""
    v = b"0002"
    body = struct.pack("!BB", 1, len(v)) + v + struct.pack("!6d", 1, 0, 2, 3, 0, 4)
    tag = hmac.new(RouteId._key(SETTINGS), b"m/" + body, hashlib.sha256).digest()[:12]
    text = base64.urlsafe_b64encode(body + tag).rstrip(b"=").decode()
    assert RouteId.decode(text, "m", SETTINGS) == RouteId(
        "0002", (1.0, 0.0, 2.0), (3.0, 0.0, 4.0), None, ()
    )


def test_a_position_is_on_the_highest_floor_below_it():
    assert level_of(1.5, [0.0]) == 0
    assert level_of(-0.3, [0.0]) == 0  # a map whose floor fit sits a little high
    assert level_of(1.5, [0.0, 3.4]) == 0
    assert level_of(4.9, [0.0, 3.4]) == 1
    assert level_of(3.3, [0.0, 3.4]) == 0  # on the stairs, below the upper floor
