"""The map version document: one immutable JSON file per built map (DESIGN.md convention 6).

``road_map_to_json`` writes everything needed to rebuild the RoadMap exactly, plus views for
readers that cannot evaluate polynomials (dashboards, the GIS export, other languages):

- ``format`` / ``version``: what this is; ``road_map_from_json`` refuses other versions.
- ``frame``: the local metric frame's origin (ml.geo.LocalFrame.to_dict), so x_m / y_m below
  are metres east / north of it, and lat / lon follow from them.
- ``sample_step_m``: the map's sampling step (the paper samples every 1 m).
- ``nodes``: id, centre x_m / y_m and lat / lon, radius_m; already merged (ml.roadmap.graph),
  so rebuilding must not merge them again. Ids ``w<k>`` are the build's waypoints along long
  roads (ml.roadmap.proposals.waypoints), not the area's nodes.
- ``roads``: the directed roads, with the turns that leave each one's end (the graph).
- ``segments``: per road and turn segment: id (its ``str``), kind ``road`` / ``turn``, the
  nodes, length_m, n_traversals, n_samples, the polynomial ``poly`` (``coef`` rows
  [x, y] of u^0, u^1, ...; with u = (d - t0_m) / scale_m) and the 1 m samples ``x_m`` /
  ``y_m`` (rounded to SAMPLE_DECIMALS: a view, the polynomial is the truth).
- ``bounds_m`` / ``bounds_wgs84``: bounding box of the samples and the node discs.
- ``meta``: the caller's own JSON-safe data (area, build config, source drives, ...).

Floats are written by ``json`` as their shortest repr, which parses back to the same double,
so a rebuilt map's polynomials are bit-identical to the original's. Lists are in sorted order
and ``map_json_bytes`` sorts keys, so one map always gives the same bytes (content address).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from ml.geo import LocalFrame
from ml.poly import Poly
from ml.roadmap.graph import Intersection, NodeIndex, RoadId, SegmentId, TurnId
from ml.roadmap.map import RoadMap, Segment, successors

FloatArray = npt.NDArray[np.float64]

FORMAT = "navloc.roadmap"
VERSION = 1
SAMPLE_DECIMALS = 4  # 0.1 mm: far below the fit error, a third of the full repr's bytes


def _road_fields(road: RoadId) -> dict[str, Any]:
    return {"from_node": road.from_node, "to_node": road.to_node, "variant": road.variant}


def _segment_doc(road_map: RoadMap, seg_id: SegmentId) -> dict[str, Any]:
    seg = road_map.segments[seg_id]
    _, xy = road_map.samples(seg_id)
    doc: dict[str, Any] = {
        "id": str(seg_id),
        "length_m": float(seg.length_m),
        "n_traversals": int(seg.n_traversals),
        "n_samples": int(seg.n_samples),
        "poly": {
            "coef": [[float(x), float(y)] for x, y in seg.poly.coef],
            "t0_m": float(seg.poly.t0_s),
            "scale_m": float(seg.poly.scale_s),
        },
        "x_m": [round(float(v), SAMPLE_DECIMALS) for v in xy[:, 0]],
        "y_m": [round(float(v), SAMPLE_DECIMALS) for v in xy[:, 1]],
    }
    if isinstance(seg_id, TurnId):
        doc |= {
            "kind": "turn",
            "node": seg_id.node,
            "from_node": seg_id.in_road.from_node,
            "to_node": seg_id.out_road.to_node,
            "in_road": _road_fields(seg_id.in_road),
            "out_road": _road_fields(seg_id.out_road),
        }
    else:
        doc |= {"kind": "road", **_road_fields(seg_id)}
    return doc


def _bounds_m(road_map: RoadMap) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) of every sample and every node disc."""
    pts = [road_map.samples(s)[1] for s in road_map.segments]
    c, r = road_map.nodes.centres_m, road_map.nodes.radii_m[:, None]
    pts += [c - r, c + r]
    xy = np.concatenate(pts)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _check_json_safe(meta: dict[str, Any]) -> None:
    try:
        json.dumps(meta, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"meta must be JSON-safe (no NaN, str keys): {e}") from e


def road_map_to_json(
    road_map: RoadMap, frame: LocalFrame, meta: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The map version document (see the module docstring); JSON-safe, deterministic."""
    meta = dict(meta or {})
    _check_json_safe(meta)
    seg_ids = sorted(road_map.segments, key=str)
    nodes = list(road_map.nodes.nodes)
    lat, lon = frame.to_wgs84([n.x_m for n in nodes], [n.y_m for n in nodes])
    x0, y0, x1, y1 = _bounds_m(road_map)
    corners_lat, corners_lon = frame.to_wgs84([x0, x1, x1, x0], [y0, y0, y1, y1])
    return {
        "format": FORMAT,
        "version": VERSION,
        "frame": frame.to_dict(),
        "sample_step_m": float(road_map.sample_step_m),
        "nodes": [
            {
                "id": n.node_id,
                "x_m": float(n.x_m),
                "y_m": float(n.y_m),
                "lat": float(a),
                "lon": float(b),
                "radius_m": float(n.radius_m),
            }
            for n, a, b in zip(nodes, lat, lon, strict=True)
        ],
        "roads": [
            {
                "id": str(r),
                **_road_fields(r),
                "length_m": float(road_map.segments[r].length_m),
                "turns": [str(t) for t in successors(r, road_map.segments)],
            }
            for r in road_map.roads()
        ],
        "segments": [_segment_doc(road_map, s) for s in seg_ids],
        "bounds_m": {"x_min": x0, "y_min": y0, "x_max": x1, "y_max": y1},
        # The box of the metric box's corners: tmerc meridians converge, so this holds the
        # map within the frame's scale error (< 1e-5 within tens of km of the origin).
        "bounds_wgs84": {
            "lat_min": float(corners_lat.min()),
            "lon_min": float(corners_lon.min()),
            "lat_max": float(corners_lat.max()),
            "lon_max": float(corners_lon.max()),
        },
        "meta": meta,
    }


def map_json_bytes(doc: dict[str, Any]) -> bytes:
    """Canonical bytes of a document: sorted keys, no whitespace, no NaN; hash these."""
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


# --------------------------------------------------------------------------- reading


def _field(doc: dict[str, Any], key: str, where: str) -> Any:
    if key not in doc:
        raise ValueError(f"map document: {where} lacks {key!r}")
    return doc[key]


def _road_id(doc: dict[str, Any], where: str) -> RoadId:
    return RoadId(
        str(_field(doc, "from_node", where)),
        str(_field(doc, "to_node", where)),
        int(_field(doc, "variant", where)),
    )


def _segment_id(doc: dict[str, Any], where: str) -> SegmentId:
    kind = _field(doc, "kind", where)
    if kind == "road":
        return _road_id(doc, where)
    if kind == "turn":
        turn = TurnId(
            _road_id(_field(doc, "in_road", where), f"{where}.in_road"),
            _road_id(_field(doc, "out_road", where), f"{where}.out_road"),
        )
        if turn.in_road.to_node != turn.out_road.from_node:
            raise ValueError(f"map document: {where} turns between roads that do not meet")
        return turn
    raise ValueError(f"map document: {where}.kind must be 'road' or 'turn', got {kind!r}")


def _segment(doc: dict[str, Any], where: str) -> Segment:
    seg_id = _segment_id(doc, where)
    if str(seg_id) != doc.get("id", str(seg_id)):
        raise ValueError(f"map document: {where}.id {doc.get('id')!r} != {seg_id}")
    poly_doc = _field(doc, "poly", where)
    coef = np.asarray(_field(poly_doc, "coef", f"{where}.poly"), dtype=np.float64)
    if coef.ndim != 2 or coef.shape[1] != 2:
        raise ValueError(f"map document: {where}.poly.coef must be rows of [x, y]")
    poly = Poly(
        coef=coef,
        t0_s=float(_field(poly_doc, "t0_m", f"{where}.poly")),
        scale_s=float(_field(poly_doc, "scale_m", f"{where}.poly")),
    )
    length = float(_field(doc, "length_m", where))
    if not (math.isfinite(length) and length >= 0):
        raise ValueError(f"map document: {where}.length_m must be finite and >= 0")
    return Segment(
        seg_id,
        length,
        poly,
        int(_field(doc, "n_traversals", where)),
        int(_field(doc, "n_samples", where)),
    )


def road_map_from_json(doc: dict[str, Any]) -> tuple[RoadMap, LocalFrame]:
    """Rebuild (RoadMap, LocalFrame) from road_map_to_json's document; ValueError if malformed.

    The samples in the document are ignored: the map is rebuilt from its polynomials, which
    the document holds exactly.
    """
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise ValueError(
            f"map document: expected format {FORMAT!r} version {VERSION}, "
            f"got {doc.get('format')!r} version {doc.get('version')!r}"
        )
    frame_doc = _field(doc, "frame", "document")
    frame = LocalFrame(
        float(_field(frame_doc, "origin_lat_deg", "frame")),
        float(_field(frame_doc, "origin_lon_deg", "frame")),
    )
    nodes = tuple(
        Intersection(
            str(_field(n, "id", f"nodes[{i}]")),
            float(_field(n, "x_m", f"nodes[{i}]")),
            float(_field(n, "y_m", f"nodes[{i}]")),
            float(_field(n, "radius_m", f"nodes[{i}]")),
        )
        for i, n in enumerate(_field(doc, "nodes", "document"))
    )
    if not nodes:
        raise ValueError("map document: nodes is empty")
    segments: dict[SegmentId, Segment] = {}
    for i, s in enumerate(_field(doc, "segments", "document")):
        seg = _segment(s, f"segments[{i}]")
        if seg.seg_id in segments:
            raise ValueError(f"map document: segment {seg.seg_id} appears twice")
        segments[seg.seg_id] = seg
    known = {n.node_id for n in nodes}
    for seg_id in segments:
        road = seg_id.in_road if isinstance(seg_id, TurnId) else seg_id
        if road.from_node not in known or road.to_node not in known:
            raise ValueError(f"map document: segment {seg_id} names a node not in nodes")
    # NodeIndex(...) and not NodeIndex.build: the nodes were merged when the map was built.
    road_map = RoadMap(NodeIndex(nodes), segments, float(_field(doc, "sample_step_m", "document")))
    return road_map, frame
