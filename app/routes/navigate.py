"""POST /v1/navigate: route and the next 7 s of trajectory from a frame (issue 17, driver)."""

from typing import Annotated

from fastapi import APIRouter, File, Form, Request, UploadFile

from app.db import session_scope
from app.deps import DriverAuth, SessionFactoryDep
from app.errors import Problem
from app.ratelimit import InferRateLimit
from app.routes.localize import (
    FRAME_PROBLEMS,
    AreaField,
    FrameFile,
    SessionField,
    SmoothingField,
    TimeField,
    runtime_of,
)
from app.runtime.service import (
    PAST_FRAMES,
    check_destination,
    decode_image,
    guidance,
    localize,
    serving,
)
from app.runtime.sessions import session_key
from app.schemas import NavigateRead

router = APIRouter(tags=["guidance"])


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
    factory: SessionFactoryDep,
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
    smoothing: SmoothingField = None,
) -> NavigateRead:
    """Localizes the frame (as /v1/localize), routes from there to `destination` on the
    active map, and predicts the 7-point trajectory (car frame and lat/lon) with the active
    navigator, with the speed and steering of each second. A destination the car's road
    cannot reach on the directed road graph is a 422 `destination_unreachable`."""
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
    # The transaction is opened here, in the route's thread, not by SessionDep: its
    # generator's enter and exit would be two more thread-pool hops per request, for two
    # read-only queries. It ends (commits) before the nets run.
    with session_scope(factory) as session:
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
    check_destination(nav, destination)
    key = session_key(principal.fleet_id, nav.area.id, session_id) if session_id else None
    located = localize(loc, runtime, image, key, session_id, t_s, smoothing)
    return guidance(nav, runtime, located, image, past_given or None, destination)
