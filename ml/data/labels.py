"""The best labels for a drive: one answer for `GET /v1/drives/{id}/labels` and for training.

A drive has its GPS-only labels (the annotate step's labels.npz) and, for each map version
built over it, labels refined by that map (the slow GPS error the map build estimated, taken
off). Refined labels are used only while they are current: refined from the very GPS-only
labels the drive has now (a re-annotation makes them stale), by a map version that is active
in its area. Among several (a drive through two areas), the one that refined most frames wins.
Pure data in, data out: the caller reads the refs from wherever it keeps them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class LabelsRef:
    """A drive's GPS-only labels file."""

    key: str  # where the caller stores it (a storage key or a path)
    sha256: str

    @property
    def map_version(self) -> None:
        return None


@dataclass(frozen=True)
class RefinedLabelsRef:
    """Labels refined by one map version."""

    key: str
    sha256: str
    area_id: str
    map_version: int
    active: bool  # the version is its area's active one
    source_sha256: str  # sha256 of the GPS-only labels it refined
    frames_refined: int  # labelled frames whose position the map moved

    def is_current(self, gps: LabelsRef) -> bool:
        return self.source_sha256 == gps.sha256


def usable_refined(gps: LabelsRef, refined: Iterable[RefinedLabelsRef]) -> list[RefinedLabelsRef]:
    """The refined labels that may replace gps: active and current, best first."""
    ok = (r for r in refined if r.active and r.is_current(gps))
    # Ties broken by area id, then version, so the choice never depends on query order.
    return sorted(ok, key=lambda r: (-r.frames_refined, r.area_id, -r.map_version))


def best_labels(
    gps: LabelsRef, refined: Iterable[RefinedLabelsRef]
) -> LabelsRef | RefinedLabelsRef:
    """Refined by an active map where current, else the GPS-only labels."""
    usable = usable_refined(gps, refined)
    return usable[0] if usable else gps
