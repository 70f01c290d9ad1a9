"""The committed OpenAPI document matches the app (`make openapi` regenerates it)."""

import json
from pathlib import Path

from app.config import Settings
from app.main import create_app

COMMITTED = Path(__file__).resolve().parents[2] / "openapi" / "openapi.json"


def test_openapi_has_not_drifted(tmp_path: Path) -> None:
    current = create_app(Settings(data_dir=tmp_path)).openapi()
    committed = json.loads(COMMITTED.read_text())
    assert committed == json.loads(json.dumps(current)), "run `make openapi` and commit the result"


def test_openapi_documents_the_upload_and_drive_routes() -> None:
    paths = json.loads(COMMITTED.read_text())["paths"]
    assert {"post", "get"} <= set(paths["/v1/drives"])
    assert {"head", "patch", "delete"} <= set(paths["/v1/uploads/{upload_id}"])
