"""`indoornav refresh ID PHOTOS_DIR [--gcp FILE]`: photos of an area that changed, added to
the current map version as grow adds them; the old points and photos they contradict are
retired (pipeline/mapping/refresh.py), the floor plan and navigation mesh are rebuilt, and
the result is published as a new version. The summary's `change` says what was retired
and why. Runs the worker's refresh job in this process, as `indoornav grow` does."""

from __future__ import annotations

from indoornav.commands.grow import register_onto_map


def register(sub) -> None:
    register_onto_map(sub, "refresh", "refresh a changed area of a map with new photos",
                      "directory of the new photos of the changed area")  # fmt: skip
