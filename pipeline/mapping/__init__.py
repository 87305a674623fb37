"""Map building: SfM with pycolmap, parallel work on Ray (pipeline.parallel).

Steps, each a module with typed inputs and a written output:
features -> pairs (+ retrieval) -> matching -> mapper (+ merge) -> georef -> bundle.
`build.build_map` runs them all; `grow.grow_map` adds a photo set to an existing bundle.
"""

from pipeline.mapping.build import BuildOptions, BuildSummary, build_map
from pipeline.mapping.grow import GrowError, grow_map

__all__ = ["BuildOptions", "BuildSummary", "GrowError", "build_map", "grow_map"]
