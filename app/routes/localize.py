"""POST /v1/localize: where is the car, from one camera frame (issue 17, driver role)."""

from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, Request, UploadFile

from app.db import session_scope
from app.deps import DriverAuth, SessionFactoryDep
from app.errors import problems
from app.ratelimit import InferRateLimit
from app.runtime.service import Runtime, decode_image, localize, serving
from app.runtime.sessions import session_key
from app.schemas import LocalizationRead

router = APIRouter(tags=["guidance"])

SESSION_PATTERN = r"^[A-Za-z0-9_.:-]{1,100}$"
FrameFile = Annotated[
    UploadFile, File(description="The camera frame, JPEG or PNG, at most 4096 px a side.")
]
AreaField = Annotated[str, Form(description="The area the car drives in.")]
SessionField = Annotated[
    str | None,
    Form(
        alias="session",
        pattern=SESSION_PATTERN,
        description="Any id the phone keeps for one drive: estimates are then smoothed over "
        "its recent frames (Ours4 by default, or `smoothing`), and /v1/navigate finds its past "
        "frames there.",
    ),
]
SmoothingField = Annotated[
    Literal["ours3", "ours4"] | None,
    Form(
        description="A session's smoothing: ours4 (a particle filter on the road graph, the "
        "default: the localization benchmark's best) or ours3 (projection onto the map and a "
        "line fit over the last seconds); default: the model's serving spec's, else ours4. "
        "A PoseNet localizer (no dot map) always smooths with ours3."
    ),
]
TimeField = Annotated[
    float | None,
    Form(
        allow_inf_nan=False,
        description="The frame's time in seconds on the phone's clock (any origin, "
        "increasing); default: the server's clock at arrival.",
    ),
]


def runtime_of(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


# Besides the shared problems: an area of another fleet or none (404), no active map or model
# (409), a frame too large (413) or not an image (415).
FRAME_PROBLEMS = problems(404, 409, 413, 415)


@router.post(
    "/v1/localize",
    response_model=LocalizationRead,
    summary="Localize a frame",
    responses=FRAME_PROBLEMS,
    dependencies=[InferRateLimit],
)
def localize_frame(
    request: Request,
    principal: DriverAuth,
    factory: SessionFactoryDep,
    frame: FrameFile,
    area_id: AreaField,
    session_id: SessionField = None,
    t_s: TimeField = None,
    smoothing: SmoothingField = None,
) -> LocalizationRead:
    """The car's position on the area's active map (local frame and lat/lon), heading, the
    segment and distance along it, from the active localizer; or `localized: false` and
    why. A plain `def`: FastAPI runs it, and the net, in its thread pool."""
    image = decode_image(frame.file.read(), "frame")
    runtime = runtime_of(request)
    # The transaction is opened here, in the route's thread, not by SessionDep: its
    # generator's enter and exit would be two more thread-pool hops per request, for one
    # read-only query. It ends (commits) before the net runs.
    with session_scope(factory) as session:
        found = serving(session, runtime, principal.fleet_id, area_id, "localizer")
    key = session_key(principal.fleet_id, found.area.id, session_id) if session_id else None
    return localize(found, runtime, image, key, session_id, t_s, smoothing).read
