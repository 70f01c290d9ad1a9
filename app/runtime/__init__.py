"""Loaded maps and models for the inference routes (DESIGN.md: app/runtime/).

- maps.py: map versions loaded once per process (analytical map, projector, routing graph),
  route and collection planning;
- models.py: model versions loaded once per process (torch or onnxruntime, through ml.infer,
  imported lazily so the API starts without torch until a model is asked for);
- sessions.py: a driver session's recent frames, in Redis or in-process;
- service.py: localize() and navigate(), what the routes call (from a thread pool).

The names of maps.py stay importable from `app.runtime`, where they lived before.
"""

from app.runtime.maps import (
    BUILD_STATE_PREFIX,
    MAP_CORRECTIONS,
    MAP_DOCUMENT,
    MAP_GEOJSON,
    MAP_PNG,
    LoadedMap,
    MapCache,
    PlanResult,
    collection_plan,
    refined_labels_name,
    route_from,
    route_geojson,
    route_read,
)

__all__ = [
    "BUILD_STATE_PREFIX",
    "MAP_CORRECTIONS",
    "MAP_DOCUMENT",
    "MAP_GEOJSON",
    "MAP_PNG",
    "LoadedMap",
    "MapCache",
    "PlanResult",
    "collection_plan",
    "refined_labels_name",
    "route_from",
    "route_geojson",
    "route_read",
]
