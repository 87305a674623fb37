"""Several photos taken at one spot -> one position, with outlier rejection.

A user turning on the spot takes photos in different directions; each is localised on its
own. The photos that agree form the consensus: every found photo is tried as a seed, its
support is the inlier count of the found photos within `radius_m` of it, and the seed
with the most support wins (a one-dimensional RANSAC over photos, exhaustive because there
are few). The position is the inlier-weighted mean of the consensus members; the heading and
orientation are those of the member with the most inliers (the photos face different ways,
so averaging their headings would mean nothing).
"""

from __future__ import annotations

import numpy as np

# How far apart the camera centres of photos taken "at one spot" can be: a turn on the spot
# with the phone at arm's length, plus localisation error.
SPOT_RADIUS_M = 0.5


def combine_at_spot(answers: list[dict], radius_m: float = SPOT_RADIUS_M) -> dict:
    """Combine /localize answers of photos taken at one spot.

    Returns {"found", "position", "heading_deg", "cam_from_world", "inliers",
    "map_version", "photos_used", "photos_rejected": [{"index", "reason"}], "spread_m"}
    or {"found": false, "reason", "photos_rejected"}."""
    rejected: list[dict] = []
    found: list[int] = []
    for i, a in enumerate(answers):
        if a.get("found"):
            found.append(i)
        else:
            rejected.append({"index": i, "reason": a.get("reason", "not found")})
    if not found:
        return {"found": False, "reason": "no photo was localised", "photos_rejected": rejected}
    versions = {answers[i].get("map_version") for i in found}
    if len(versions) > 1:
        # A map swap between photos: positions from different versions need not agree.
        latest = answers[found[-1]].get("map_version")
        for i in [j for j in found if answers[j].get("map_version") != latest]:
            rejected.append({"index": i, "reason": "localised on another map version"})
        found = [j for j in found if answers[j].get("map_version") == latest]
    pos = np.array([answers[i]["position"] for i in found], dtype=float)
    w = np.array([max(int(answers[i].get("inliers", 1)), 1) for i in found], dtype=float)
    dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    support = (dist <= radius_m) @ w
    seed = int(np.argmax(support))
    members = np.nonzero(dist[seed] <= radius_m)[0]
    for j in range(len(found)):
        if j not in members:
            rejected.append(
                {
                    "index": found[j],
                    "reason": f"{dist[seed, j]:.2f} m from the consensus of the other photos",
                }
            )
    # Two photos that disagree with nothing to break the tie: neither can be trusted.
    if len(members) == 1 and len(found) == 2:
        return {
            "found": False,
            "reason": f"the photos disagree by {dist[0, 1]:.2f} m",
            "photos_rejected": sorted(rejected, key=lambda r: r["index"]),
        }
    mw = w[members]
    position = (pos[members] * mw[:, None]).sum(axis=0) / mw.sum()
    best = found[int(members[np.argmax(mw)])]
    spread = float(np.max(np.linalg.norm(pos[members] - position, axis=1)))
    return {
        "found": True,
        "position": [round(float(v), 4) for v in position],
        "heading_deg": answers[best]["heading_deg"],
        "cam_from_world": answers[best]["cam_from_world"],
        "level": answers[best].get("level", 0),
        "inliers": int(mw.sum()),
        "map_version": answers[best].get("map_version"),
        "photos_used": sorted(found[int(m)] for m in members),
        "photos_rejected": sorted(rejected, key=lambda r: r["index"]),
        "spread_m": round(spread, 4),
    }
