"""The demo's phone client waits out the key's inference limit (Retry-After) instead of failing:
`make demo` sends a drive's frames faster than real time and met 429 there."""

import httpx

from app.config import Settings
from app.demo_loop import post_within_rate
from app.main import create_app
from app.server import serve_in_thread
from tests.conftest import FleetKeys


def test_post_within_rate_waits_out_a_429(settings: Settings, fleet: FleetKeys) -> None:
    limited = settings.model_copy(update={"rate_infer_per_s": 2.0, "rate_infer_burst": 1})
    data = {"area_id": "no-such-area"}
    files = {"frame": ("f.png", b"not a frame", "image/png")}
    with (
        serve_in_thread(create_app(limited)) as url,
        httpx.Client(base_url=url, headers=fleet.headers("driver"), timeout=60) as client,
    ):
        first = client.post("/v1/localize", data=data, files=files)
        assert first.status_code != 429, first.text
        refused = client.post("/v1/localize", data=data, files=files)
        assert refused.status_code == 429 and refused.headers["Retry-After"]
        answered, elapsed_ms = post_within_rate(client, "/v1/localize", data=data, files=files)
    assert answered.status_code == first.status_code, answered.text
    assert elapsed_ms > 0
