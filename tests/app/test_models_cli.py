"""`navloc models ...` against a real server: the CLI is the API's registry calls."""

from pathlib import Path

from typer.testing import CliRunner

from app.cli import app
from app.config import Settings
from app.models import ModelState
from tests.app.test_models import make_area, make_model
from tests.conftest import FleetKeys

runner = CliRunner()


def test_models_cli_list_promote_rollback_onnx(
    base_url: str, settings: Settings, fleet: FleetKeys, tmp_path: Path
) -> None:
    world = make_area(settings, fleet)
    first = make_model(settings, fleet, world, version=1, state=ModelState.candidate, onnx=b"x1")
    worse = make_model(
        settings,
        fleet,
        world,
        version=2,
        state=ModelState.candidate,
        score=3.0,
        beside=first,
        beside_score=2.0,
    )
    auth = ["--url", base_url, "--key", fleet.admin]
    assert runner.invoke(app, ["models", "promote", first, *auth]).exit_code == 0
    refused = runner.invoke(app, ["models", "promote", worse, *auth])
    assert refused.exit_code == 1 and "worse than the active model" in refused.output
    forced = runner.invoke(app, ["models", "promote", worse, "--force", *auth])
    assert forced.exit_code == 0, forced.output
    listed = runner.invoke(app, ["models", "list", "--area-id", world.area_id, *auth])
    assert listed.exit_code == 0 and first in listed.output and worse in listed.output
    back = runner.invoke(app, ["models", "rollback", worse, *auth])
    assert back.exit_code == 0 and f"{first} is active again" in back.output
    out = tmp_path / "m.onnx"
    assert runner.invoke(app, ["models", "onnx", first, "--out", str(out), *auth]).exit_code == 0
    assert out.read_bytes() == b"x1"
    # No driver may train: the CLI reports the API's 403.
    denied = runner.invoke(
        app,
        [
            "train",
            world.area_id,
            "--config",
            "localizer:ours2",
            "--url",
            base_url,
            "--key",
            fleet.driver,
        ],
    )
    assert denied.exit_code == 1 and "403" in denied.output
