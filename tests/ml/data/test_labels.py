"""best_labels: refined by an active map where current, else GPS-only."""

from ml.data.labels import LabelsRef, RefinedLabelsRef, best_labels, usable_refined

GPS = LabelsRef("jobs/j1/labels.npz", "a" * 64)


def _refined(
    area: str, version: int, *, active: bool = True, source: str = "a" * 64, frames: int = 100
) -> RefinedLabelsRef:
    return RefinedLabelsRef(
        key=f"maps/{area}/{version}/labels-d1.npz",
        sha256=f"{area}{version}".ljust(64, "0"),
        area_id=area,
        map_version=version,
        active=active,
        source_sha256=source,
        frames_refined=frames,
    )


def test_no_refined_labels_gives_gps() -> None:
    assert best_labels(GPS, []) is GPS
    assert best_labels(GPS, []).map_version is None


def test_current_active_refined_labels_win() -> None:
    r = _refined("area1", 2)
    assert best_labels(GPS, [r]) == r


def test_stale_refined_labels_are_not_used() -> None:
    # Refined from labels the drive no longer has (it was annotated again).
    assert best_labels(GPS, [_refined("area1", 2, source="b" * 64)]) is GPS


def test_inactive_versions_are_not_used() -> None:
    old = _refined("area1", 1, active=False, frames=500)
    new = _refined("area1", 2, active=True, frames=50)
    assert best_labels(GPS, [old, new]) == new
    assert best_labels(GPS, [old]) is GPS


def test_most_frames_refined_wins_then_area_id() -> None:
    a = _refined("area-a", 1, frames=80)
    b = _refined("area-b", 4, frames=120)
    c = _refined("area-c", 1, frames=120)
    assert best_labels(GPS, [a, c, b]) == b
    assert usable_refined(GPS, [c, a, b]) == [b, c, a]
