"""`navloc models ...` and `navloc train`: the registry through the API (issue 17).

The same calls as the HTTP routes, with an admin key (NAVLOC_API_KEY): retrain an area,
list and inspect models, promote (refused when worse unless --force), roll back, and
download a model's ONNX export.
"""

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer
from rich.console import Console
from rich.table import Table

models_app = typer.Typer(help="Trained models: list, show, promote, rollback, onnx.")
# Wide when writing to a file or a pipe, so ids are never wrapped.
console = Console(width=None if sys.stdout.isatty() else 200)

ApiUrl = Annotated[str, typer.Option(envvar="NAVLOC_API_URL", help="The navloc API.")]
ApiKey = Annotated[str, typer.Option(envvar="NAVLOC_API_KEY", help="An admin key.")]


def _call(method: str, url: str, key: str, path: str, **kwargs: Any) -> httpx.Response:
    resp = httpx.request(
        method,
        url.rstrip("/") + path,
        headers={"Authorization": f"Bearer {key}"},
        timeout=60,
        **kwargs,
    )
    if resp.status_code >= 400:
        body = resp.json()
        console.print(f"[red]{resp.status_code}: {body.get('detail')}[/] {body.get('fix', '')}")
        raise typer.Exit(1)
    return resp


def _headline(model: dict[str, Any]) -> str:
    h = model.get("headline")
    if not h or h.get("candidate") is None:
        return ""
    active = "" if h.get("active") is None else f" (active {h['active']:.3f})"
    return f"{h['metric']} {h['candidate']:.3f}{active}"


@models_app.command("list")
def models_list(
    url: ApiUrl = "http://127.0.0.1:8000",
    key: ApiKey = "",
    area_id: str = "",
    kind: str = "",
    state: str = "",
) -> None:
    """The fleet's models, newest first."""
    params = {k: v for k, v in {"area_id": area_id, "kind": kind, "state": state}.items() if v}
    rows = _call("GET", url, key, "/v1/models", params=params).json()
    table = Table("id", "area", "kind", "config", "v", "state", "map", "headline")
    for m in rows:
        stale = " [yellow]stale[/]" if m["stale"] else ""
        table.add_row(
            m["id"],
            m["area_id"],
            m["kind"],
            m["config_name"],
            str(m["version"]),
            m["state"],
            f"{m['map_version']}{stale}",
            _headline(m),
        )
    console.print(table)


@models_app.command("show")
def models_show(model_id: str, url: ApiUrl = "http://127.0.0.1:8000", key: ApiKey = "") -> None:
    """One model with its metrics, evaluation and lineage, as JSON."""
    console.print_json(json.dumps(_call("GET", url, key, f"/v1/models/{model_id}").json()))


@models_app.command("promote")
def models_promote(
    model_id: str,
    url: ApiUrl = "http://127.0.0.1:8000",
    key: ApiKey = "",
    force: Annotated[bool, typer.Option(help="Promote even when worse than the active.")] = False,
    reason: str = "",
) -> None:
    """Make the model its area's active one (refused when worse, unless --force)."""
    body = {"force": force, "reason": reason}
    m = _call("POST", url, key, f"/v1/models/{model_id}/promote", json=body).json()
    console.print(f"{m['id']} is now the active {m['kind']} of area {m['area_id']}")


@models_app.command("rollback")
def models_rollback(model_id: str, url: ApiUrl = "http://127.0.0.1:8000", key: ApiKey = "") -> None:
    """Retire the active model and make the one it replaced active again."""
    m = _call("POST", url, key, f"/v1/models/{model_id}/rollback").json()
    console.print(f"{m['id']} is active again")


@models_app.command("onnx")
def models_onnx(
    model_id: str,
    out: Annotated[Path, typer.Option(help="Where to write the .onnx file.")],
    url: ApiUrl = "http://127.0.0.1:8000",
    key: ApiKey = "",
) -> None:
    """Download the model's ONNX export."""
    data = _call("GET", url, key, f"/v1/models/{model_id}/onnx").content
    out.write_bytes(data)
    console.print(f"wrote {out} ({len(data)} bytes)")


def train(
    area_id: str,
    config: Annotated[
        list[str],
        typer.Option(
            help='kind:name[:json task_options], e.g. localizer:ours2:\'{"method": "ours2"}\''
        ),
    ],
    url: ApiUrl = "http://127.0.0.1:8000",
    key: ApiKey = "",
    steps: int = 200,
    batch_size: int = 16,
    budget_s: Annotated[float, typer.Option(help="Wall-clock budget per run; 0: none.")] = 0.0,
    drive: Annotated[list[str] | None, typer.Option(help="Drives to learn from.")] = None,
) -> None:
    """Retrain nets of an area on its active map (POST /v1/areas/{id}/train)."""
    configs = []
    for spec in config:
        kind, name, *rest = spec.split(":", 2)
        options = json.loads(rest[0]) if rest else {}
        configs.append(
            {
                "kind": kind,
                "name": name,
                "task_options": options,
                "steps": steps,
                "batch_size": batch_size,
            }
        )
    body: dict[str, Any] = {"configs": configs, "drive_ids": drive or None}
    if budget_s > 0:
        body["budget_s"] = budget_s
    queued = _call("POST", url, key, f"/v1/areas/{area_id}/train", json=body).json()
    for model, job in zip(queued["models"], queued["jobs"], strict=True):
        console.print(
            f"model {model['id']} ({model['kind']} {model['config_name']}): job {job['id']}"
        )
