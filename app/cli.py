"""The `navloc` command: serve, keys, db, uploads, openapi and the demo."""

import json
import logging
from pathlib import Path
from typing import Annotated

import typer
import uvicorn
from rich.console import Console

from app.config import Settings
from app.models import Role

app = typer.Typer(help="navloc: learn to localize and guide a car from a phone camera.")
keys_app = typer.Typer(help="API keys.")
db_app = typer.Typer(help="Database schema.")
uploads_app = typer.Typer(help="Resumable uploads.")
app.add_typer(keys_app, name="keys")
app.add_typer(db_app, name="db")
app.add_typer(uploads_app, name="uploads")
console = Console()


def _alembic_ini() -> Path:
    """The source tree's alembic.ini, or the working directory's (an installed image)."""
    for candidate in (Path(__file__).resolve().parent.parent, Path.cwd()):
        if (candidate / "alembic.ini").is_file():
            return candidate / "alembic.ini"
    raise typer.BadParameter("alembic.ini not found; run from the navloc checkout")


def migrate(settings: Settings, revision: str = "head") -> None:
    """Bring the schema to `revision` (Alembic)."""
    from alembic import command
    from alembic.config import Config

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    cfg = Config(str(_alembic_ini()))
    cfg.set_main_option("sqlalchemy.url", settings.resolved_database_url)
    cfg.attributes["configure_logger"] = False
    command.upgrade(cfg, revision)


@db_app.command("upgrade")
def db_upgrade(revision: str = "head") -> None:
    """Apply migrations up to REVISION."""
    migrate(Settings(), revision)
    console.print(f"database at [bold]{revision}[/]")


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (NAVLOC_HOST).")] = None,
    port: Annotated[int | None, typer.Option(help="Port (NAVLOC_PORT).")] = None,
) -> None:
    """Run the API (migrating the database first)."""
    from app.main import create_app

    settings = Settings()
    logging.basicConfig(level=settings.log_level.upper())
    migrate(settings)
    uvicorn.run(
        create_app(settings),
        host=host or settings.host,
        port=port or settings.port,
        log_level=settings.log_level,
    )


@keys_app.command("create")
def keys_create(
    fleet: Annotated[str, typer.Option(help="Fleet name; created if new.")],
    role: Annotated[Role, typer.Option(help="device, driver or admin.")],
    name: Annotated[str, typer.Option(help="A label for the key.")] = "",
) -> None:
    """Create an API key (bootstraps a fleet's first admin). The key is shown once."""
    from app.auth import create_key, get_or_create_fleet
    from app.db import make_engine, make_sessionmaker, session_scope

    settings = Settings()
    migrate(settings)
    engine = make_engine(settings.resolved_database_url)
    with session_scope(make_sessionmaker(engine)) as session:
        key, plaintext = create_key(session, get_or_create_fleet(session, fleet), role, name)
        key_id = key.id
    engine.dispose()
    console.print(
        f"key id {key_id} ({role.value}, fleet {fleet}); store it now, it is not shown again:"
    )
    typer.echo(plaintext)


@uploads_app.command("sweep")
def uploads_sweep() -> None:
    """Expire unfinished uploads past their Upload-Expires and free their bytes."""
    from app.db import make_engine, make_sessionmaker
    from app.sweep import sweep_expired_uploads

    settings = Settings()
    engine = make_engine(settings.resolved_database_url)
    swept = sweep_expired_uploads(make_sessionmaker(engine), settings.resolved_upload_dir)
    engine.dispose()
    console.print(f"expired {swept} uploads")


@app.command()
def openapi(
    out: Annotated[Path, typer.Option(help="Where to write it.")] = Path("openapi/openapi.json"),
) -> None:
    """Write the OpenAPI document (committed; a test fails on drift)."""
    from app.main import create_app

    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(create_app(Settings()).openapi(), indent=2, sort_keys=True) + "\n")
    console.print(f"wrote {out}")


@app.command()
def demo(
    data_dir: Annotated[Path, typer.Option(help="Fresh data dir for the demo.")] = Path("var/demo"),
) -> None:
    """The whole pipeline on the embedded default: serve, make keys, upload drives as a phone."""
    from app.demo import run_demo

    run_demo(data_dir, console)


def main() -> None:
    app()
