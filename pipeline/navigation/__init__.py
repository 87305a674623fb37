"""Navigation: floor plan from the metric point cloud, navigation mesh, routes, instructions.

Build side (`floorplan`, `navmesh`, `build`) and query side (`route`, `instructions`,
`projection`, `minimap`, `service`) are separate modules: the query side only reads the
versioned artefacts in `meshfile` and never imports the build side (as in Recast/Detour).
This package file imports nothing so that importing the query side stays light.
"""
