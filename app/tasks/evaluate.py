"""`evaluate.model`: the shadow evaluation of a candidate beside the active model (issue 17).

Both are scored by ml/evaluate (the only place metrics come from, DESIGN.md #14) on the same
held-out drives: the candidate's test split, with today's best labels. The active model
decodes on the grid of the map it learned, so it is scored with its own map document. The
record keeps both figure sets and which model was active, so a promotion compares like with
like (app/registry.py), and says when the active model had seen those drives in training
(its score is then flattering, and the comparison favours keeping it).
"""

import json
import tempfile
from pathlib import Path
from typing import Any

from app import registry
from app.db import session_scope
from app.jobkinds import EVALUATE_MODEL
from app.jobs import JobContext, JobFailed, job_handler
from app.models import MapVersion, ModelVersion, utcnow
from app.runtime import MAP_DOCUMENT
from app.tasks.common import materialize
from app.tasks.train import model_inputs, prepare_data

LOCALIZER_ROWS = ("ours3",)  # the post-processing sessions serve, when the net has it


def _download_run(ctx: JobContext, files: dict[str, Any], run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in (registry.CHECKPOINT, registry.CONFIG):
        if name not in files:
            raise JobFailed(f"the model has no {name} stored")
        materialize(ctx, files[name]["storage_key"], run_dir / name)
    return run_dir


def _score(kind: str, run_dir: Path, manifest: Path, out_dir: Path) -> dict[str, Any]:
    """The headline-bearing figures of one run on the manifest's test drives."""
    if kind == "localizer":
        from ml.evaluate.localize_run import evaluate_localizer

        report = evaluate_localizer(run_dir, manifest, out_dir)
        rows: dict[str, Any] = report["rows"]  # type: ignore[assignment]
        row = next((r for r in LOCALIZER_ROWS if r in rows), str(report["method"]))
        pooled: dict[str, Any] = rows[row]["pooled"]
        return {"row": row, **pooled, "infer_ms": rows[row]["infer_ms"]}
    from ml.evaluate.navigate_run import evaluate_navigator

    result = evaluate_navigator(run_dir, manifest, out_dir)
    everything = result["all"]
    return {
        "row": "all",
        "n": everything["n"],
        "ade_m": everything["ade_m"],
        "fde_m": everything["fde_m"],
        "speed_mae_mps": everything["speed_mae_mps"],
        "steer_mae_deg": everything["steer_mae_deg"],
        "direction_acc": result["direction_acc"],
    }


@job_handler(EVALUATE_MODEL)
def evaluate_model_job(ctx: JobContext) -> dict[str, Any]:
    """Shadow evaluation of a candidate model (module docstring)."""
    model_id = str(ctx.payload["model_id"])
    inputs = model_inputs(ctx, model_id)
    with session_scope(ctx.factory) as session:
        model = session.get(ModelVersion, model_id)
        assert model is not None  # model_inputs checked it
        files = dict(model.files)
        current = registry.active_model(session, model.area_id, model.kind)
        active: dict[str, Any] | None = None
        if current is not None and current.id != model_id:
            learned = session.get(MapVersion, current.map_version_id or "")
            if learned is not None:
                doc = learned.files[MAP_DOCUMENT]
                active = {
                    "id": current.id,
                    "files": dict(current.files),
                    "map_key": doc["storage_key"],
                    "drive_ids": set(current.drive_ids),
                    "test_drives": {
                        d
                        for d, v in current.annotation_versions.items()
                        if v.get("split") == "test"
                    },
                }
    work_root = ctx.settings.data_dir / "work"
    work_root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=work_root) as tmp:
        work = Path(tmp)
        manifest, lineage = prepare_data(ctx, inputs, work / "data")
        test_drives = sorted(d for d, v in lineage.items() if v["split"] == "test")
        ctx.progress(0.3, "scoring the candidate")
        from ml.infer import rebase_run

        cand_dir = _download_run(ctx, files, work / "candidate")
        rebase_run(cand_dir, manifest, work / "data" / "map.json")
        candidate = _score(inputs.kind, cand_dir, manifest, work / "eval-candidate")
        ctx.write_artifact("candidate.json", json.dumps(candidate, indent=1).encode())
        active_scores = None
        if active is not None:
            ctx.check_cancelled()
            ctx.progress(0.65, f"scoring the active model {active['id']}")
            act_dir = _download_run(ctx, active["files"], work / "active")
            materialize(ctx, active["map_key"], work / "active-map.json")
            rebase_run(act_dir, manifest, work / "active-map.json")
            active_scores = _score(inputs.kind, act_dir, manifest, work / "eval-active")
            ctx.write_artifact("active.json", json.dumps(active_scores, indent=1).encode())
    evaluation = {
        "metric": registry.HEADLINE[inputs.kind],
        "candidate": candidate,
        "active": active_scores,
        "active_model_id": active["id"] if active else None,
        "test_drives": test_drives,
        "active_saw_test_drives": bool(
            active and (set(test_drives) & (active["drive_ids"] - active["test_drives"]))
        ),
        "job_id": ctx.job_id,
        "evaluated_at": utcnow().isoformat(),
    }
    with session_scope(ctx.factory) as session:
        model = session.get(ModelVersion, model_id)
        if model is None:
            raise JobFailed(f"model {model_id} was deleted during its evaluation")
        model.evaluation = evaluation
        model.eval_job_id = ctx.job_id
    metric = registry.HEADLINE[inputs.kind]
    return {
        "model_id": model_id,
        "metric": metric,
        "candidate": candidate.get(metric),
        "active": (active_scores or {}).get(metric),
    }
