"""/v1/fleet/settings: a fleet's own settings, read and changed by its admins (issue 19.6).

The one setting today is blur_frames: faces and number plates are blurred before any frame of
the fleet's drives is kept for training. Turning it off (a fleet filming only its own closed
site, say) is an admin action the audit log records, old and new value; it applies to drives
annotated from then on, not to frames already stored.
"""

from fastapi import APIRouter

from app.audit import record
from app.deps import AdminAuth, SessionDep
from app.models import Fleet
from app.schemas import FleetSettingsRead, FleetSettingsUpdate

router = APIRouter(prefix="/v1", tags=["fleet"])


def _read(fleet: Fleet) -> FleetSettingsRead:
    return FleetSettingsRead(
        fleet_id=fleet.id, fleet_name=fleet.name, blur_frames=fleet.blur_frames
    )


@router.get("/fleet/settings", response_model=FleetSettingsRead, summary="The fleet's settings")
def get_fleet_settings(principal: AdminAuth, session: SessionDep) -> FleetSettingsRead:
    fleet = session.get(Fleet, principal.fleet_id)
    assert fleet is not None  # the key's fleet: keys are deleted with it
    return _read(fleet)


@router.patch(
    "/fleet/settings", response_model=FleetSettingsRead, summary="Change the fleet's settings"
)
def update_fleet_settings(
    body: FleetSettingsUpdate, principal: AdminAuth, session: SessionDep
) -> FleetSettingsRead:
    fleet = session.get(Fleet, principal.fleet_id)
    assert fleet is not None
    if body.blur_frames is not None and body.blur_frames != fleet.blur_frames:
        old, fleet.blur_frames = fleet.blur_frames, body.blur_frames
        # Only a change is an action: PATCHing the same value again leaves no entry.
        record(
            session,
            principal,
            "fleet.blur_frames",
            "fleet",
            fleet.id,
            {"old": old, "new": body.blur_frames},
        )
    return _read(fleet)
