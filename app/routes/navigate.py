"""POST /v1/navigate: route and the next 7 s of trajectory from a frame (issue 17, driver)."""

from typing import Annotated

from fastapi import APIRouter, File, Form, Request, UploadFile

from app.deps import DriverAuth, SessionDep
from app.errors import Problem
from app.ratelimit import InferRateLimit
from app.routes.localize import (
    FRAME_PROBLEMS,
    AreaField,
    FrameFile,
    SessionField,
    TimeField,
    runtime_of,
)
from app.runtime import route_geojson
from app.runtime.service import (
    decode_image,
    guide,
    localize,
    past_from_session,
    past_offsets_s,
    serving,
)
from app.runtime.sessions import session_key
from app.schemas import InstructionRead, NavigateRead, RouteRead, TrajectoryPointRead
from ml.roadmap.routing import NoRouteError, plan_route

router = APIRouter(tags=["guidance"])

PAST_FRAMES = 3


@router.post(
    "/v1/navigate",
    response_model=NavigateRead,
    summary="Guide to a node",
    responses=FRAME_PROBLEMS,
    dependencies=[InferRateLimit],
)
def navigate(
    request: Request,
    principal: DriverAuth,
    session: SessionDep,
    frame: FrameFile,
    area_id: AreaField,
    destination: Annotated[str, Form(description="The node id to drive to.")],
    past: Annotated[
        list[UploadFile] | None,
        File(
            description="3 earlier frames, newest first, as far back as the navigator was "
            "trained (by default about 0.7, 1.3 and 2.0 s before `frame`); omit them with a "
            "`session` that has seen the last 2 s of frames."
        ),
    ] = None,
    session_id: SessionField = None,
    t_s: TimeField = None,
) -> NavigateRead:
    """Localizes the frame (as /v1/localize), routes from there to `destination` on the
    active map, and predicts the 7-point trajectory (car frame and lat/lon) with the active
    navigator, with the speed and steering of each second."""
    image = decode_image(frame.file.read(), "frame")
    past_given = [decode_image(p.file.read(), f"past.{i}") for i, p in enumerate(past or [])]
    if past_given and len(past_given) != PAST_FRAMES:
        raise Problem(
            422,
            "wrong_past_frames",
            f"past has {len(past_given)} frames; the navigator needs {PAST_FRAMES}.",
            fix="Send 3 frames from about 0.7, 1.3 and 2.0 s ago, or none with a session.",
            field="past",
        )
    runtime = runtime_of(request)
    nav = serving(session, runtime, principal.fleet_id, area_id, "navigator")
    if not past_given and not session_id:
        raise Problem(
            409,
            "not_enough_history",
            "The navigator needs 3 past frames, and neither `past` nor a `session` was given.",
            fix="Send `past` (3 frames), or keep sending frames with the same `session` "
            "(to /v1/localize or here) for 2 s first.",
            field="past",
        )
    loc = serving(session, runtime, principal.fleet_id, area_id, "localizer")
    road_map = nav.active_map.road_map
    if destination not in road_map.nodes.ids():
        raise Problem(
            404,
            "node_not_found",
            f"The active map (version {nav.active.version}) has no node {destination!r}.",
            fix=f"Pick a node from GET /v1/areas/{nav.area.id}/nodes or the map document.",
            field="destination",
        )
    key = session_key(principal.fleet_id, nav.area.id, session_id) if session_id else None
    located = localize(loc, runtime, image, key, session_id, t_s)
    if located.pose is None:
        raise Problem(
            422,
            "not_localized",
            f"The frame could not be localized ({located.read.reason}); no route without "
            "a position.",
            fix="Send the next frame; with a session, a frame without a dot is bridged by "
            "the recent ones.",
            field="frame",
            extra={"localization": located.read.model_dump(mode="json")},
        )
    offsets = past_offsets_s(nav, runtime)
    past_frames = past_given or past_from_session(located.gray, located.read.t_s, offsets)
    if not past_frames:
        back = ", ".join(f"{o:g}" for o in offsets)
        raise Problem(
            409,
            "not_enough_history",
            f"The navigator needs frames from about {back} s ago; the session lacks some.",
            fix="Send `past` (3 frames), or keep sending frames with the same `session` "
            "(to /v1/localize or here) for 2 s first.",
            field="session",
        )
    x, y, heading = located.pose
    try:
        route = plan_route(
            road_map,
            nav.active_map.projector,
            (x, y),
            heading,
            destination,
            graph=nav.active_map.graph,
        )
    except NoRouteError as exc:
        raise Problem(
            422,
            "no_route",
            str(exc),
            fix="Pick a destination reachable from the road the car is on.",
            field="destination",
        ) from exc
    guided = guide(nav, runtime, image, past_frames, located.pose, list(route.segments))
    return NavigateRead(
        localization=located.read,
        route=RouteRead(
            map_version=nav.active.version,
            destination=destination,
            length_m=route.length_m,
            segments=[str(s) for s in route.segments],
            instructions=[
                InstructionRead(
                    node_id=i.node_id, maneuver=i.maneuver, angle_deg=i.angle_deg, dist_m=i.dist_m
                )
                for i in route.instructions
            ],
            geometry=route_geojson(nav.active_map, route),
        ),
        trajectory=[
            TrajectoryPointRead(
                t_s=float(k + 1),
                x_m=round(float(p[0]), 3),
                y_m=round(float(p[1]), 3),
                lat=lat,
                lon=lon,
            )
            for k, (p, (lat, lon)) in enumerate(zip(guided.traj_m, guided.traj_latlon, strict=True))
        ],
        speed_mps=guided.speed_mps,
        steering_deg=guided.steering_deg,
        past_frames="request" if past_given else "session",
        model=nav.model_read(),
        map_version=nav.active.version,
        stale=nav.model_read().stale or located.read.model.stale,
    )
