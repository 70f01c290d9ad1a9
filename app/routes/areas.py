"""/v1/areas: maps. Admins define areas and nodes and build maps; drivers read and route."""

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from sqlalchemy import select

from app import areas
from app.audit import record
from app.deps import AdminAuth, DriverAuth, JobsDep, SessionDep, StorageDep
from app.errors import Problem, problems
from app.jobkinds import map_build_spec
from app.models import Area, MapVersion, NodeStatus
from app.runtime import (
    MAP_DOCUMENT,
    LoadedMap,
    MapCache,
    collection_plan,
    route_from,
    route_read,
)
from app.schemas import (
    AcceptProposals,
    AreaCreate,
    AreaRead,
    CollectionPlanIn,
    CollectionPlanRead,
    JobRead,
    MapVersionRead,
    NodeRead,
    NodesPut,
    RouteRead,
    TurnCoverage,
)
from ml.roadmap.planning import PlanConfig
from ml.roadmap.routing import NoRouteError

router = APIRouter(prefix="/v1/areas", tags=["maps"])

# Versions are SQL INTEGERs: a number past 2^31 - 1 must be a 422, not a database error (500).
VersionPath = Annotated[int, Path(ge=1, le=2**31 - 1, description="Map version number.")]


def _loaded(request: Request, version: MapVersion) -> LoadedMap:
    """The version's analytical map, loaded once per process (versions never change)."""
    cache: MapCache = request.app.state.maps
    return cache.get(version.id, version.files[MAP_DOCUMENT]["storage_key"])


@router.post(
    "", status_code=201, response_model=AreaRead, summary="Create an area", responses=problems(409)
)
def create_area(body: AreaCreate, principal: AdminAuth, session: SessionDep) -> AreaRead:
    if session.scalar(
        select(Area).where(Area.fleet_id == principal.fleet_id, Area.name == body.name)
    ):
        raise Problem(
            409,
            "area_exists",
            f"Your fleet already has an area named {body.name!r}.",
            fix="Pick another name, or use the existing area (GET /v1/areas).",
            field="name",
        )
    b = body.bounds
    area = Area(
        fleet_id=principal.fleet_id,
        name=body.name,
        origin_lat=(b.min_lat + b.max_lat) / 2,
        origin_lon=(b.min_lon + b.max_lon) / 2,
        min_lat=b.min_lat,
        min_lon=b.min_lon,
        max_lat=b.max_lat,
        max_lon=b.max_lon,
        auto_activate=body.auto_activate,
    )
    session.add(area)
    session.flush()
    record(session, principal, "area.create", "area", area.id, {"name": area.name})
    return areas.area_read(session, area)


@router.get("", response_model=list[AreaRead], summary="List areas")
def list_areas(principal: DriverAuth, session: SessionDep) -> list[AreaRead]:
    rows = session.scalars(
        select(Area).where(Area.fleet_id == principal.fleet_id).order_by(Area.name)
    ).all()
    return [areas.area_read(session, a) for a in rows]


@router.get("/{area_id}", response_model=AreaRead, summary="Get an area")
def get_area(area_id: str, principal: DriverAuth, session: SessionDep) -> AreaRead:
    return areas.area_read(session, areas.get_area(session, principal.fleet_id, area_id))


def _nodes(area: Area, status: NodeStatus) -> list[NodeRead]:
    return [NodeRead.model_validate(n) for n in area.nodes if n.status == status.value]


@router.get("/{area_id}/nodes", response_model=list[NodeRead], summary="Accepted nodes")
def get_nodes(area_id: str, principal: DriverAuth, session: SessionDep) -> list[NodeRead]:
    return _nodes(areas.get_area(session, principal.fleet_id, area_id), NodeStatus.accepted)


@router.put(
    "/{area_id}/nodes",
    response_model=list[NodeRead],
    summary="Replace the nodes",
    responses=problems(400),
)
def put_nodes(
    area_id: str, body: NodesPut, principal: AdminAuth, session: SessionDep
) -> list[NodeRead]:
    """The admin's intersections (centre, radius) replace the accepted set; map builds use
    them instead of the proposals. An empty list goes back to building from proposals."""
    area = areas.get_area(session, principal.fleet_id, area_id)
    areas.replace_nodes(session, area, body.nodes)
    accepted = _nodes(area, NodeStatus.accepted)
    record(session, principal, "area.nodes.replace", "area", area.id, {"nodes": len(accepted)})
    return accepted


@router.get("/{area_id}/node-proposals", response_model=list[NodeRead], summary="Proposed nodes")
def get_proposals(area_id: str, principal: AdminAuth, session: SessionDep) -> list[NodeRead]:
    """Intersections found in the tracks by the latest map build, awaiting acceptance."""
    return _nodes(areas.get_area(session, principal.fleet_id, area_id), NodeStatus.proposed)


@router.post(
    "/{area_id}/node-proposals/accept",
    response_model=list[NodeRead],
    summary="Accept proposed nodes",
)
def accept_proposals(
    area_id: str, body: AcceptProposals, principal: AdminAuth, session: SessionDep
) -> list[NodeRead]:
    area = areas.get_area(session, principal.fleet_id, area_id)
    areas.accept_proposals(session, area, body.node_ids)
    record(
        session,
        principal,
        "area.proposals.accept",
        "area",
        area.id,
        {"node_ids": body.node_ids},  # null: all of them
    )
    return _nodes(area, NodeStatus.accepted)


@router.post("/{area_id}/maps", status_code=202, response_model=JobRead, summary="Build a map")
def build_map(area_id: str, principal: AdminAuth, session: SessionDep, jobs: JobsDep) -> JobRead:
    """Queues `map.build` from every annotated drive in the area (a waiting build is reused)."""
    area = areas.get_area(session, principal.fleet_id, area_id)
    job = jobs.enqueue(session, map_build_spec(principal.fleet_id, area.id))
    record(session, principal, "map.build", "area", area.id, {"job_id": job.id})
    return JobRead.model_validate(job)


@router.get("/{area_id}/maps", response_model=list[MapVersionRead], summary="Map versions")
def list_maps(area_id: str, principal: DriverAuth, session: SessionDep) -> list[MapVersionRead]:
    area = areas.get_area(session, principal.fleet_id, area_id)
    rows = session.scalars(
        select(MapVersion).where(MapVersion.area_id == area.id).order_by(MapVersion.version)
    ).all()
    return [MapVersionRead.model_validate(v) for v in rows]


@router.get("/{area_id}/maps/{version}", response_model=MapVersionRead, summary="A map version")
def get_map(
    area_id: str, version: VersionPath, principal: DriverAuth, session: SessionDep
) -> MapVersionRead:
    area = areas.get_area(session, principal.fleet_id, area_id)
    return MapVersionRead.model_validate(areas.get_version(session, area, version))


@router.post(
    "/{area_id}/maps/{version}/activate",
    response_model=MapVersionRead,
    summary="Make a version the active map",
)
def activate_map(
    area_id: str, version: VersionPath, principal: AdminAuth, session: SessionDep
) -> MapVersionRead:
    area = areas.get_area(session, principal.fleet_id, area_id)
    found = areas.get_version(session, area, version)
    areas.activate(session, area, found)
    record(
        session,
        principal,
        "map.activate",
        "map",
        found.id,
        {"area_id": area.id, "version": version},
    )
    return MapVersionRead.model_validate(found)


@router.get(
    "/{area_id}/maps/{version}/{name}",
    summary="A map document: map.json, map.geojson or map.png",
    responses={200: {"content": {"application/json": {}, "image/png": {}}}},
)
def get_map_file(
    area_id: str,
    version: VersionPath,
    name: str,
    principal: DriverAuth,
    session: SessionDep,
    storage: StorageDep,
) -> Response:
    area = areas.get_area(session, principal.fleet_id, area_id)
    found = areas.get_version(session, area, version)
    entry = found.files.get(name)
    if entry is None:
        raise Problem(
            404,
            "map_file_not_found",
            f"Map version {version} has no document {name!r}.",
            fix=f"Use one of: {', '.join(sorted(found.files))}.",
            field="name",
        )
    return Response(
        storage.get_bytes(entry["storage_key"]),
        media_type=entry["media_type"],
        headers={"ETag": f'"{entry["sha256"]}"', "Cache-Control": "max-age=31536000, immutable"},
    )


def _lat_lon(value: str, field: str) -> tuple[float, float]:
    try:
        lat_s, lon_s = value.split(",")
        lat, lon = float(lat_s), float(lon_s)
    except ValueError:
        lat, lon = float("nan"), float("nan")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise Problem(
            400,
            "invalid_position",
            f"{field}={value!r} is not `lat,lon` in WGS84 degrees.",
            fix=f"Send {field} as e.g. `60.1699,24.9384`.",
            field=field,
        )
    return lat, lon


@router.get(
    "/{area_id}/route",
    response_model=RouteRead,
    summary="Route to a node",
    responses=problems(400, 409),
)
def route(
    request: Request,
    area_id: str,
    principal: DriverAuth,
    session: SessionDep,
    storage: StorageDep,
    to: Annotated[str, Query(description="Destination node id.")],
    from_: Annotated[str, Query(alias="from", description="The car's position, `lat,lon`.")],
    heading: Annotated[
        float, Query(ge=0, lt=360, description="Direction of travel, degrees clockwise of north.")
    ],
) -> RouteRead:
    """On the active map: from the nearest segment agreeing with the heading to the node."""
    lat, lon = _lat_lon(from_, "from")
    area = areas.get_area(session, principal.fleet_id, area_id)
    version = areas.require_active(session, area)
    loaded = _loaded(request, version)
    if to not in loaded.road_map.nodes.ids():
        raise Problem(
            404,
            "node_not_found",
            f"The active map (version {version.version}) has no node {to!r}.",
            fix=f"Pick a node from GET /v1/areas/{area.id}/nodes or the map document.",
            field="to",
        )
    try:
        found = route_from(loaded, lat, lon, heading, to)
    except NoRouteError as exc:
        raise Problem(
            422,
            "no_route",
            str(exc),
            fix="Send a position on a mapped road with its direction of travel, and a node "
            "reachable from there.",
            field="from",
        ) from exc
    return route_read(loaded, version.version, to, found)


@router.post(
    "/{area_id}/collection-plan",
    response_model=CollectionPlanRead,
    summary="Plan drives that cover the missing turns",
    responses=problems(409),
)
def plan_collection(
    request: Request,
    area_id: str,
    body: CollectionPlanIn,
    principal: AdminAuth,
    session: SessionDep,
    storage: StorageDep,
) -> CollectionPlanRead:
    """The paper's route selection: simulate campaigns within the distance budget on the
    active map and keep the one that leaves the fewest turns below min_crossings."""
    area = areas.get_area(session, principal.fleet_id, area_id)
    version = areas.require_active(session, area)
    loaded = _loaded(request, version)
    config = PlanConfig(
        budget_m=body.budget_m,
        simulations=body.simulations,
        min_crossings=body.min_crossings,
        seed=body.seed,
    )
    try:
        plan = collection_plan(loaded.road_map, config, body.drives)
    except ValueError as exc:
        raise Problem(
            409,
            "map_too_small",
            str(exc),
            fix="Upload more drives of the area and rebuild its map.",
            field="area_id",
        ) from exc
    return CollectionPlanRead(
        map_version=version.version,
        length_m=plan.length_m,
        undercovered_turns=plan.undercovered_turns,
        drives=plan.drives,
        coverage=[
            TurnCoverage(
                node_id=n, from_node=a, to_node=b, mapped_traversals=m, planned_crossings=p
            )
            for n, a, b, m, p in plan.coverage
        ],
    )
