"""Recall of the face and plate blurring on real images, and its cost per frame (issue 19.6).

    .venv/bin/python bench/privacy.py            # writes bench/results/privacy.json

The images and their hand-drawn boxes are tests/data/privacy/labels.json (source and licence
of each): real photos and dashcam/action-cam frames, with or without faces and plates. A box
counts as found when a detection overlaps it with IoU >= 0.3, or when >= 50 % of its area
lies in what ml.privacy blurs (the detections grown by their margin). A detection touching
no label is a false positive (blurred for nothing: it costs training pixels, not privacy).

Also measured, apart from the recall on real images (they are not real scenes):
- composite: the two real faces pasted at dashcam sizes (24-96 px wide) into the real
  comma2k19 dashcam frame at 1280x720, where the real set has no small face (with the
  default config, and detecting at 1280 px instead of 640);
- cost: CPU seconds per frame (process time, one thread) at 320x180 ... 1920x1080 with the
  default config (detection capped at 640 px wide) and uncapped, on the same dashcam frame;
- speedup (--compare-rev REV, default 54f1e6a: the window-by-window evaluator): ml/privacy.py
  of that git revision loaded beside today's, both timed alternately on the same frames in
  the same run (the machine is shared: only a ratio taken this way means anything), and
  their boxes compared.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import matplotlib
import numpy as np
import numpy.typing as npt

from ml.privacy import Box, PrivacyConfig, detect, grown_box

REPO_ROOT = Path(__file__).resolve().parents[1]
LABELS = REPO_ROOT / "tests" / "data" / "privacy" / "labels.json"
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
RESULT = REPO_ROOT / "bench" / "results" / "privacy.json"
IOU_FOUND = 0.3
BLURRED_FOUND = 0.5
U8Array = npt.NDArray[np.uint8]
Rect = tuple[int, int, int, int]


def load_image(ref: str) -> U8Array | None:
    """RGB uint8 of a labels.json image reference; None when ../shared/data is absent."""
    name, _, frame = ref.partition("#frame=")
    if name.startswith("matplotlib:"):
        path = Path(matplotlib.get_data_path()) / "sample_data" / name.removeprefix("matplotlib:")
    elif name.startswith("shared:"):
        path = SHARED_DATA / name.removeprefix("shared:")
        if not path.exists():
            return None
    else:
        path = REPO_ROOT / name
    if frame:
        import av

        with av.open(str(path)) as container:
            for i, decoded in enumerate(container.decode(video=0)):
                if i == int(frame):
                    return np.asarray(decoded.to_ndarray(format="rgb24"), dtype=np.uint8)
        raise ValueError(f"{ref}: the video has no frame {frame}")
    bgr = cv2.imread(str(path))
    if bgr is None:
        raise ValueError(f"{ref}: not an image")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def iou(a: Rect, b: Rect) -> float:
    inter = max(0, min(a[2], b[2]) - max(a[0], b[0])) * max(0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def blurred_fraction(
    label: Rect, boxes: list[Box], config: PrivacyConfig, size: tuple[int, int]
) -> float:
    """Share of the label's area inside the union of the areas ml.privacy blurs."""
    mask = np.zeros((size[1], size[0]), dtype=bool)
    for b in boxes:
        x0, y0, x1, y1 = grown_box(b, config, (1.0, 1.0), size)
        mask[y0:y1, x0:x1] = True
    x0, y0, x1, y1 = label
    return float(mask[y0:y1, x0:x1].mean()) if x1 > x0 and y1 > y0 else 0.0


def _rect(b: Box) -> Rect:
    return b.x0, b.y0, b.x1, b.y1


def score_image(
    image: U8Array, labels: list[dict[str, Any]], config: PrivacyConfig
) -> tuple[list[dict[str, Any]], list[Box], float]:
    """Per label: found, best IoU, blurred share; the detections; CPU seconds."""
    began = time.process_time()
    boxes = detect(image, config)
    cpu_s = time.process_time() - began
    size = (image.shape[1], image.shape[0])
    scored = []
    for label in labels:
        rect: Rect = tuple(label["box"])
        best = max((iou(rect, _rect(b)) for b in boxes), default=0.0)
        share = blurred_fraction(rect, boxes, config, size)
        scored.append(
            {
                "kind": label["kind"],
                "box": list(rect),
                "best_iou": round(best, 3),
                "blurred_frac": round(share, 3),
                "found": best >= IOU_FOUND or share >= BLURRED_FOUND,
            }
        )
    return scored, boxes, cpu_s


def real_set(config: PrivacyConfig) -> dict[str, Any]:
    data = json.loads(LABELS.read_text())
    per_kind: dict[str, list[bool]] = {"face": [], "plate": []}
    missed, images, skipped, false_positives = [], [], [], []
    for entry in data["images"]:
        image = load_image(entry["image"])
        if image is None:
            skipped.append(entry["image"])
            continue
        scored, boxes, cpu_s = score_image(image, entry["boxes"], config)
        for s in scored:
            per_kind[s["kind"]].append(s["found"])
            if not s["found"]:
                missed.append(
                    {"image": entry["image"], **{k: v for k, v in s.items() if k != "found"}}
                )
        labels: list[Rect] = [tuple(lb["box"]) for lb in entry["boxes"]]
        for b in boxes:
            if all(iou(_rect(b), lb) < 0.1 for lb in labels):
                false_positives.append(
                    {"image": entry["image"], "kind": b.kind, "box": list(_rect(b))}
                )
        images.append(
            {
                "image": entry["image"],
                "size_px": [image.shape[1], image.shape[0]],
                "faces": sum(lb["kind"] == "face" for lb in entry["boxes"]),
                "plates": sum(lb["kind"] == "plate" for lb in entry["boxes"]),
                "detections": [{"kind": b.kind, "box": list(_rect(b))} for b in boxes],
                "cpu_s": round(cpu_s, 3),
            }
        )
        print(f"{entry['image']}: {len(boxes)} detections, {cpu_s:.2f} s CPU")

    def recall(found: list[bool]) -> float | None:
        return round(sum(found) / len(found), 3) if found else None

    return {
        "faces_recall": recall(per_kind["face"]),
        "plates_recall": recall(per_kind["plate"]),
        "faces": len(per_kind["face"]),
        "plates": len(per_kind["plate"]),
        "images": len(images),
        "images_skipped": skipped,
        "missed": missed,
        "false_positives": false_positives,
        "per_image": images,
    }


def _dashcam_frame(size: tuple[int, int]) -> U8Array | None:
    frame = load_image("shared:comma2k19_example1_seg40/preview.png")
    if frame is None:
        return None
    return np.asarray(cv2.resize(frame, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def composite(config: PrivacyConfig) -> dict[str, Any] | None:
    """The real faces pasted (with a margin of their photo) into a real dashcam frame."""
    scene = _dashcam_frame((1280, 720))
    if scene is None:
        return None
    data = {e["image"]: e for e in json.loads(LABELS.read_text())["images"]}
    faces = []
    for ref in ("matplotlib:grace_hopper.jpg", "tests/data/privacy/astronaut_skimage.jpg"):
        photo = load_image(ref)
        assert photo is not None
        x0, y0, x1, y1 = data[ref]["boxes"][0]["box"]
        # The head and a half-face margin around it: a pedestrian's head, not a cut-out face.
        mx, my = (x1 - x0) // 2, (y1 - y0) // 2
        crop = photo[max(0, y0 - my) : y1 + my, max(0, x0 - mx) : x1 + mx]
        faces.append((crop, (x0 - max(0, x0 - mx), y0 - max(0, y0 - my), x1 - x0, y1 - y0)))
    by_size: dict[str, list[bool]] = {}
    for face_px in (24, 32, 48, 64, 96):
        for (crop, (fx, fy, fw, fh)), (px, py) in zip(
            faces * 2, [(200, 300), (900, 330), (560, 280), (1050, 250)], strict=True
        ):
            k = face_px / fw
            patch = cv2.resize(
                crop,
                (round(crop.shape[1] * k), round(crop.shape[0] * k)),
                interpolation=cv2.INTER_AREA,
            )
            frame = scene.copy()
            ph, pw = patch.shape[:2]
            frame[py : py + ph, px : px + pw] = patch[: 720 - py, : 1280 - px]
            label = {
                "kind": "face",
                "box": [
                    px + round(fx * k),
                    py + round(fy * k),
                    px + round((fx + fw) * k),
                    py + round((fy + fh) * k),
                ],
            }
            [s], _, _ = score_image(frame, [label], config)
            by_size.setdefault(str(face_px), []).append(bool(s["found"]))
    return {
        "frame": "comma2k19 preview.png resized to 1280x720, faces pasted at 4 places",
        "faces_recall_by_face_width_px": {k: round(sum(v) / len(v), 3) for k, v in by_size.items()},
    }


def cost() -> dict[str, Any] | None:
    out: dict[str, Any] = {}
    configs = {
        "default (detect at <= 640 px wide)": PrivacyConfig(),
        "uncapped": PrivacyConfig(max_width_px=4096),
    }
    for name, config in configs.items():
        row = {}
        for size in ((320, 180), (640, 360), (1280, 720), (1920, 1080)):
            frame = _dashcam_frame(size)
            if frame is None:
                return None
            detect(frame[:64, :64].copy(), config)  # the compiled loop loaded before timing
            began = time.process_time()
            detect(frame, config)
            row[f"{size[0]}x{size[1]}"] = round(time.process_time() - began, 3)
        out[name] = row
    return {"cpu_s_per_frame": out, "frame": "comma2k19 preview.png resized"}


def _module_at(rev: str, where: Path) -> ModuleType:
    """ml/privacy.py as it was at git revision `rev`, importable beside today's."""
    code = subprocess.run(
        ["git", "show", f"{rev}:ml/privacy.py"],
        cwd=REPO_ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    (where / "privacy_data").symlink_to(REPO_ROOT / "ml" / "privacy_data")
    path = where / "privacy_at_rev.py"
    path.write_text(code)
    spec = importlib.util.spec_from_file_location("privacy_at_rev", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["privacy_at_rev"] = module  # numba's cache wants the module importable
    spec.loader.exec_module(module)
    return module


def speedup(rev: str, repeats: int = 3) -> dict[str, Any] | None:
    """CPU per frame of the evaluator at `rev` and today's, timed alternately (median of
    `repeats`), at the default config, and whether their boxes agree."""
    sizes = ((320, 180), (640, 360), (1280, 720))
    frames = {f"{w}x{h}": _dashcam_frame((w, h)) for w, h in sizes}
    if any(f is None for f in frames.values()):
        return None
    with tempfile.TemporaryDirectory() as tmp:
        old = _module_at(rev, Path(tmp))
        config, old_config = PrivacyConfig(), old.PrivacyConfig()
        warm = np.zeros((64, 64, 3), dtype=np.uint8)
        detect(warm, config)
        old.detect(warm, old_config)
        rows: dict[str, Any] = {}
        for size, frame in frames.items():
            assert frame is not None
            times: dict[str, list[float]] = {"before": [], "after": []}
            for _ in range(repeats):
                for key, run, cfg in (
                    ("before", old.detect, old_config),
                    ("after", detect, config),
                ):
                    began = time.process_time()
                    boxes = run(frame, cfg)
                    times[key].append(time.process_time() - began)
                    if key == "before":
                        before_boxes = [(b.kind, b.x0, b.y0, b.x1, b.y1) for b in boxes]
                    else:
                        after_boxes = [(b.kind, b.x0, b.y0, b.x1, b.y1) for b in boxes]
            before, after = (sorted(v)[len(v) // 2] for v in (times["before"], times["after"]))
            rows[size] = {
                "cpu_s_before": round(before, 4),
                "cpu_s_after": round(after, 4),
                "ratio": round(before / after, 2),
                "same_boxes": before_boxes == after_boxes,
            }
            print(f"speedup {size}: {rows[size]}")
    return {"rev": rev, "frame": "comma2k19 preview.png resized", "default_config": rows}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=RESULT)
    parser.add_argument(
        "--compare-rev", default="54f1e6a", help="git revision whose evaluator to time beside"
    )
    args = parser.parse_args()
    config = PrivacyConfig()
    # The compiled evaluator loaded (or compiled) before anything is timed.
    detect(np.zeros((64, 64, 3), dtype=np.uint8), config)
    result: dict[str, Any] = {"config": config.to_json(), **real_set(config)}
    result["composite"] = composite(config)
    # The same with detection at 1280 px: what the smaller faces would cost (see "cost").
    result["composite_detect_1280px"] = composite(PrivacyConfig(max_width_px=1280))
    result["cost"] = cost()
    result["speedup"] = speedup(args.compare_rev) if args.compare_rev else None
    result["note"] = (
        "faces/plates: how many labelled boxes the real set has; recall None when it has none. "
        "CPU seconds are process time on the machine that ran it (shared, loaded: compare "
        "ratios, not absolutes)."
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(
        json.dumps(
            {k: result[k] for k in ("faces_recall", "plates_recall", "faces", "plates", "images")}
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
