"""A served world (ml/sim/served.py) registered in the database: an area around its map, the
prepared map as the area's active version 1, and the two trained runs as the area's active
localizer and navigator, their files in the configured storage (issue 17).

What the inference benchmark (bench/serve.py) serves without running the whole pipeline
through the API (that is `make demo`, ten minutes); the inference tests can use it too.
"""

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from app import areas
from app.config import Settings
from app.db import make_engine, make_sessionmaker, session_scope
from app.models import Area, MapVersion, ModelState, ModelVersion, utcnow
from app.runtime.maps import MAP_DOCUMENT
from app.storage import Storage, storage_from_settings
from ml.roadmap.mapjson import road_map_from_json
from ml.sim.served import RUN_FILES, Served

AREA_MARGIN_M = 200.0  # the area's box around the map's roads


@dataclass
class ServedArea:
    area_id: str
    map_ids: list[str]  # map version ids, oldest first
    models: dict[str, str]  # kind -> model id


def _put(storage: Storage, key: str, data: bytes) -> dict[str, Any]:
    storage.put_bytes(key, data)
    return {
        "storage_key": key,
        "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data),
        "media_type": "application/octet-stream",
    }


def register_served(
    settings: Settings, fleet_id: str, served: Served, name: str = "town"
) -> ServedArea:
    """The area, its active map version 1 and both runs as its active models (version 1)."""
    doc = json.loads(served.map_json.read_text())
    road_map, frame = road_map_from_json(doc)
    xy = np.concatenate([road_map.samples(s)[1] for s in road_map.segments])
    lat, lon = frame.to_wgs84(
        np.array([xy[:, 0].min() - AREA_MARGIN_M, xy[:, 0].max() + AREA_MARGIN_M]),
        np.array([xy[:, 1].min() - AREA_MARGIN_M, xy[:, 1].max() + AREA_MARGIN_M]),
    )
    storage = storage_from_settings(settings)
    factory = make_sessionmaker(make_engine(settings.resolved_database_url))
    with session_scope(factory) as session:
        area = Area(
            fleet_id=fleet_id,
            name=name,
            origin_lat=frame.origin_lat_deg,
            origin_lon=frame.origin_lon_deg,
            min_lat=float(lat[0]),
            min_lon=float(lon[0]),
            max_lat=float(lat[1]),
            max_lon=float(lon[1]),
        )
        session.add(area)
        session.flush()
        version = MapVersion(
            area_id=area.id,
            fleet_id=fleet_id,
            version=1,
            active=False,
            input_sha256="0" * 64,
            node_source="accepted",
            files={
                MAP_DOCUMENT: _put(
                    storage, f"served/{area.id}/{MAP_DOCUMENT}", served.map_json.read_bytes()
                )
            },
        )
        session.add(version)
        session.flush()
        areas.activate(session, area, version)
        models = {}
        for kind, run in served.runs.items():
            files = {
                n: _put(storage, f"served/{area.id}/{kind}/{n}", (run / n).read_bytes())
                for n in RUN_FILES
            }
            config = json.loads((run / "config.json").read_text())
            model = ModelVersion(
                fleet_id=fleet_id,
                area_id=area.id,
                kind=kind,
                config_name=str(config["task_options"].get("method", kind)),
                version=1,
                state=ModelState.active.value,
                map_version_id=version.id,
                map_version=1,
                train_config={"task": kind, "steps": config.get("steps")},
                drive_ids=[],
                annotation_versions={},
                files=files,
                metrics={},
                promoted_at=utcnow(),
            )
            session.add(model)
            session.flush()
            models[kind] = model.id
        return ServedArea(area.id, [version.id], models)
