"""ml.privacy: faces found in real photos and blurred; frames without any kept bit for bit;
the frames writer blurs every stored frame when asked (issue 19.6)."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import numpy.typing as npt
import pytest
from matplotlib import cbook

from ml.data.frames import FrameStore
from ml.frames import FramesConfig, extract_frames
from ml.privacy import Box, PrivacyConfig, blur_boxes, blur_private, detect, detect_multiscale

DATA = Path(__file__).resolve().parents[1] / "data" / "privacy"
REPO = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO.parent / "shared" / "data"
# Hand-labelled face of matplotlib's sample photo (x0, y0, x1, y1): brow to chin, ear to ear.
HOPPER_FACE = (160, 150, 360, 330)


def _rgb(path: Path) -> npt.NDArray[np.uint8]:
    bgr = cv2.imread(str(path))
    assert bgr is not None, path
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def hopper() -> npt.NDArray[np.uint8]:
    return _rgb(Path(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)))


def sidewalk() -> npt.NDArray[np.uint8]:
    """A real GoPro frame of a sidewalk and parking lot, nobody in it (tests/data/privacy)."""
    return _rgb(DATA / "sidewalk_hero7_424x240.jpg")


def _iou(box: Box, label: tuple[int, int, int, int]) -> float:
    x0, y0 = max(box.x0, label[0]), max(box.y0, label[1])
    x1, y1 = min(box.x1, label[2]), min(box.y1, label[3])
    inter = max(0, x1 - x0) * max(0, y1 - y0)
    area = (label[2] - label[0]) * (label[3] - label[1])
    return inter / (box.area_px + area - inter)


def _std(image: npt.NDArray[np.uint8], box: tuple[int, int, int, int]) -> float:
    x0, y0, x1, y1 = box
    return float(image[y0:y1, x0:x1].astype(np.float64).std())


def _detail(image: npt.NDArray[np.uint8], box: tuple[int, int, int, int]) -> float:
    """Variance of the Laplacian of the box's luma: the fine detail a face is known by."""
    x0, y0, x1, y1 = box
    region = np.ascontiguousarray(image[y0:y1, x0:x1])
    gray = region if region.ndim == 2 else cv2.cvtColor(region, cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(gray.astype(np.float64), cv2.CV_64F).var())


def obscured(
    after: npt.NDArray[np.uint8], before: npt.NDArray[np.uint8], box: tuple[int, int, int, int]
) -> bool:
    """The box's pixel variance dropped and 90 % of its fine detail is gone."""
    return _std(after, box) < _std(before, box) and _detail(after, box) < 0.1 * _detail(before, box)


def test_the_face_in_a_real_photo_is_found_and_blurred() -> None:
    image = hopper()
    blurred, boxes = blur_private(image, PrivacyConfig())
    faces = [b for b in boxes if b.kind == "face"]
    assert max(_iou(b, HOPPER_FACE) for b in faces) >= 0.5, faces
    # The face's detail is gone...
    assert obscured(blurred, image, HOPPER_FACE)
    # ...and away from every grown box the photo is untouched.
    assert np.array_equal(blurred[:, :60], image[:, :60])
    assert not np.array_equal(blurred, image)


def test_a_frame_without_faces_or_plates_is_returned_unchanged() -> None:
    image = sidewalk()
    blurred, boxes = blur_private(image, PrivacyConfig())
    assert boxes == []
    assert blurred is image


def test_detection_is_deterministic() -> None:
    image = hopper()
    first, second = blur_private(image, PrivacyConfig()), blur_private(image, PrivacyConfig())
    assert first[1] == second[1]
    assert np.array_equal(first[0], second[0])


def test_only_the_kinds_asked_for_are_searched() -> None:
    assert detect(hopper(), PrivacyConfig(faces=False, plates=True)) == []


def test_boxes_scale_to_a_smaller_copy_of_the_frame() -> None:
    image = hopper()
    box = Box("face", *HOPPER_FACE, neighbors=5)
    small = np.asarray(cv2.resize(image, (256, 300), interpolation=cv2.INTER_AREA), np.uint8)
    out = blur_boxes(small, [box], PrivacyConfig(), (0.5, 0.5))
    half = (80, 75, 180, 165)
    assert obscured(out, small, half)
    assert np.array_equal(out[:, :60], small[:, :60])


def test_bad_configs_and_frames_are_refused() -> None:
    with pytest.raises(ValueError, match="scale_factor"):
        PrivacyConfig(scale_factor=1.0)
    with pytest.raises(ValueError, match="min_face_px"):
        PrivacyConfig(min_face_px=10)
    with pytest.raises(ValueError, match="uint8 RGB"):
        detect(np.zeros((10, 10), dtype=np.uint8), PrivacyConfig())


def face_video(path: Path, n_frames: int = 6) -> Path:
    """A real H.264 MP4 at 30 fps: the sidewalk frame at 640x360 with the photo's face (and
    shoulders) pasted at (400, 40), 150 px wide: a passer-by near the camera."""
    scene = np.asarray(cv2.resize(sidewalk(), (640, 360)), dtype=np.uint8)
    face = hopper()[100:400, 110:410]
    scene[40:190, 400:550] = np.asarray(cv2.resize(face, (150, 150)), dtype=np.uint8)
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=30, options={"preset": "veryfast"})
        stream.width, stream.height, stream.pix_fmt = 640, 360, "yuv420p"
        stream.codec_context.time_base = Fraction(1, 30)
        for i in range(n_frames):
            frame = av.VideoFrame.from_ndarray(scene, format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, 30)
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    return path


# The pasted face, in px of a 320x180 stored frame (half of the video's 640x360).
STORED_FACE = (215, 35, 260, 80)
GRAY_FACE = (108, 18, 130, 40)  # the same in the 160x90 grayscale frames


def test_stored_frames_are_blurred_when_privacy_is_on(tmp_path: Path) -> None:
    video = face_video(tmp_path / "face.mp4")
    raw_config = FramesConfig(past_offsets_s=(0.1,))
    blur_config = FramesConfig(past_offsets_s=(0.1,), privacy=PrivacyConfig())
    raw = FrameStore(extract_frames(raw_config, video, 0.0, tmp_path / "raw"))
    blurred_dir = extract_frames(blur_config, video, 0.0, tmp_path / "blurred")
    blurred = FrameStore(blurred_dir)
    assert len(raw) == len(blurred) >= 2
    for i in range(len(raw)):
        before, after = raw[i][0], blurred[i][0]
        assert obscured(after, before, STORED_FACE)
        assert np.array_equal(after[:, :150], before[:, :150])  # the sidewalk is untouched
    # The motion branch's grayscale past frames (160x90) are blurred too.
    assert len(blurred.gray_t_s) >= 1
    for j in range(len(blurred.gray_t_s)):
        assert obscured(blurred.gray(j), raw.gray(j), GRAY_FACE)
    privacy = json.loads((blurred_dir / "meta.json").read_text())["privacy"]
    assert privacy["frames_searched"] == len(blurred)
    assert privacy["faces"] >= len(blurred)
    assert privacy["frames_with_boxes"] == len(blurred)
    # Without privacy the config (and so the frames' key) is what it was before the option.
    assert "privacy" not in raw_config.to_json()
    assert "privacy" not in json.loads((tmp_path / "raw" / "meta.json").read_text())


def _labelled_image(ref: str) -> npt.NDArray[np.uint8] | None:
    """An image of labels.json by its reference; None when ../shared/data is not here."""
    name, _, frame = ref.partition("#frame=")
    if name.startswith("matplotlib:"):
        return hopper() if name.endswith("grace_hopper.jpg") else None
    path = SHARED_DATA / name.removeprefix("shared:") if name.startswith("shared:") else REPO / name
    if not path.exists():
        return None
    if not frame:
        return _rgb(path)
    with av.open(str(path)) as container:
        for i, decoded in enumerate(container.decode(video=0)):
            if i == int(frame):
                return np.asarray(decoded.to_ndarray(format="rgb24"), dtype=np.uint8)
    raise AssertionError(f"{ref}: no frame {frame}")


def test_boxes_are_those_of_the_window_by_window_evaluator_on_the_labelled_images() -> None:
    """The row-wide evaluator finds what the former one (OpenCV's order, window by window)
    found, to the pixel: the final boxes at 640 and 1280 px, and every cascade's groups
    with min_neighbors=0, which change when any single raw window does."""
    pinned = json.loads((DATA / "pinned_boxes.json").read_text())["images"]
    configs = {"default": PrivacyConfig(), "detect_1280px": PrivacyConfig(max_width_px=1280)}
    checked = 0
    for ref, want in pinned.items():
        image = _labelled_image(ref)
        if image is None:
            continue
        for name, config in configs.items():
            got = [[b.kind, b.x0, b.y0, b.x1, b.y1, b.neighbors] for b in detect(image, config)]
            assert got == want["boxes"][name], (ref, name)
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        h, w = gray.shape
        if w > 640:
            gray = cv2.resize(gray, (640, round(h * 640 / w)), interpolation=cv2.INTER_AREA)
        gray = np.asarray(cv2.equalizeHist(gray), dtype=np.uint8)
        for cascade, min_w_px in (("frontal", 20), ("profile", 20), ("plate", 60)):
            groups = detect_multiscale(cascade, gray, 1.2, min_w_px, 0)
            got_groups = sorted([[int(v) for v in r] + [n] for r, n in groups])
            assert got_groups == want["groups"][cascade], (ref, cascade)
        checked += 1
    # The two photos in the repository (and matplotlib's) are always there.
    assert checked >= 3
