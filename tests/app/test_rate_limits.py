"""Per-key rate limits (issue 19 part 8): 429 problem+json with Retry-After, per key, reset by
time, in process and in a real Redis shared by two app instances, on real uvicorn servers.

The limiter's clock is given (app.state.rate_limiter) so each test stands at exact instants:
the refusal after the burst and the reset after the refill are checked without sleeping. One
Redis test keeps the Redis server's own clock, the one production uses."""

import base64
import hashlib
import io
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from PIL import Image
from pydantic import ValidationError

from app.config import Settings
from app.errors import PROBLEM_MEDIA_TYPE
from app.main import create_app
from app.ratelimit import RateKind, RateLimiter
from app.server import serve_in_thread
from tests.conftest import TEST_RATE_LIMITS, FleetKeys, drive_body

REDIS_URL = "redis://127.0.0.1:6379/0"
GPX = Path(__file__).resolve().parents[1] / "data" / "gps" / "gpx10_speed.gpx"
# The shipped defaults, whatever tests/conftest.py raises them to for every other test.
DEFAULT_RATES = {name: Settings.model_fields[name].default for name in TEST_RATE_LIMITS}


class FrozenClock:
    """Seconds that move only when the test says so."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


@contextmanager
def served(settings: Settings, clock: FrozenClock | None) -> Iterator[httpx.Client]:
    app = create_app(settings)
    app.state.rate_limiter = RateLimiter(settings, clock)
    with serve_in_thread(app) as url, httpx.Client(base_url=url, timeout=60) as client:
        yield client


def png_bytes() -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (64, 36), (90, 90, 90)).save(out, format="PNG")
    return out.getvalue()


FRAME = png_bytes()


def localize(client: httpx.Client, key: str) -> httpx.Response:
    # An area that does not exist: a permitted call answers 404 after the limiter counted it.
    return client.post(
        "/v1/localize",
        headers={"Authorization": f"Bearer {key}"},
        files={"frame": ("frame.png", FRAME, "image/png")},
        data={"area_id": "no-such-area"},
    )


def assert_refused(resp: httpx.Response, retry_after_s: int | None = None) -> int:
    assert resp.status_code == 429, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
    body = resp.json()
    assert body["code"] == "rate_limited"
    assert body["status"] == 429
    assert body["detail"]
    assert "Retry-After" in body["fix"]
    waited = int(resp.headers["Retry-After"])
    assert waited >= 1
    if retry_after_s is not None:
        assert waited == retry_after_s
    return waited


def with_rates(settings: Settings, **rates: Any) -> Settings:
    return settings.model_copy(update=rates)


def test_default_inference_limit_refuses_a_flood_and_resets(
    settings: Settings, fleet: FleetKeys
) -> None:
    """The shipped defaults (20/s, bursts of 40), in process: 40 frames at one instant pass,
    the 41st is a 429 with Retry-After 1; one interval later one more passes; after the
    refill a whole burst passes again. The key's neighbour is never affected."""
    clock = FrozenClock()
    with served(with_rates(settings, **DEFAULT_RATES), clock) as client:
        burst = DEFAULT_RATES["rate_infer_burst"]
        for _ in range(burst):
            assert localize(client, fleet.driver).status_code == 404
        assert_refused(localize(client, fleet.driver), retry_after_s=1)
        # Another key of the same fleet (admins may localize) has its own bucket.
        assert localize(client, fleet.admin).status_code == 404

        clock.now_s += 1 / DEFAULT_RATES["rate_infer_per_s"]  # one emission interval
        assert localize(client, fleet.driver).status_code == 404
        assert_refused(localize(client, fleet.driver))

        clock.now_s += burst / DEFAULT_RATES["rate_infer_per_s"]  # a full refill
        for _ in range(burst):
            assert localize(client, fleet.driver).status_code == 404
        assert_refused(localize(client, fleet.driver), retry_after_s=1)


def test_defaults_never_refuse_a_phone() -> None:
    """Ten minutes of a phone at 10 frames/s plus a navigate every 3 s, and of 256 KiB tus
    chunks at 100 Mbit/s: the default limits refuse none of it."""
    clock = FrozenClock()
    limiter = RateLimiter(Settings(**DEFAULT_RATES), clock)
    refused_infer = 0
    for tick in range(10 * 60 * 10):
        clock.now_s = 1000.0 + tick / 10
        refused_infer += limiter.wait_s(RateKind.infer, "phone") > 0
        if tick % 30 == 0:
            refused_infer += limiter.wait_s(RateKind.infer, "phone") > 0
    assert refused_infer == 0
    chunks_per_s = 100e6 / 8 / (256 * 1024)
    refused_upload = 0
    for chunk in range(int(10 * 60 * chunks_per_s)):
        clock.now_s = 5000.0 + chunk / chunks_per_s
        refused_upload += limiter.wait_s(RateKind.upload, "phone") > 0
    assert refused_upload == 0
    # ...while the same key sending twice that fast is refused within the ten minutes.
    for chunk in range(int(10 * 60 * chunks_per_s * 2)):
        clock.now_s = 9000.0 + chunk / (2 * chunks_per_s)
        refused_upload += limiter.wait_s(RateKind.upload, "phone") > 0
    assert refused_upload > 0


def b64(value: str) -> str:
    return base64.b64encode(value.encode()).decode()


def test_tus_patch_refused_keeps_tus_headers_and_resumes(
    settings: Settings, fleet: FleetKeys
) -> None:
    """Uploads count drive creation, tus creation and each PATCH: the PATCH past the burst
    is a 429 that still carries Tus-Resumable, HEAD (not counted) still answers the offset,
    and after Retry-After the same PATCH completes the upload."""
    clock = FrozenClock()
    limited = with_rates(settings, rate_upload_per_min=60, rate_upload_burst=3)
    data = GPX.read_bytes()
    half = len(data) // 2
    tus = {"Tus-Resumable": "1.0.0", **fleet.headers("device")}
    with served(limited, clock) as client:
        drive = client.post("/v1/drives", json=drive_body(), headers=fleet.headers("device"))
        assert drive.status_code == 201, drive.text
        meta = {
            "drive_id": drive.json()["id"],
            "kind": "gps",
            "filename": GPX.name,
            "sha256": hashlib.sha256(data).hexdigest(),
        }
        created = client.post(
            "/v1/uploads",
            headers={
                **tus,
                "Upload-Length": str(len(data)),
                "Upload-Metadata": ",".join(f"{k} {b64(v)}" for k, v in meta.items()),
            },
        )
        assert created.status_code == 201, created.text
        url = created.headers["Location"]
        octets = {**tus, "Content-Type": "application/offset+octet-stream"}

        first = client.patch(url, headers={**octets, "Upload-Offset": "0"}, content=data[:half])
        assert first.status_code == 204, first.text
        second = client.patch(
            url, headers={**octets, "Upload-Offset": str(half)}, content=data[half:]
        )
        assert_refused(second, retry_after_s=1)
        assert second.headers["Tus-Resumable"] == "1.0.0"
        head = client.head(url, headers=tus)
        assert head.status_code == 200
        assert head.headers["Upload-Offset"] == str(half)
        # The admin key of the fleet uploads too, from its own bucket.
        other = client.post("/v1/drives", json=drive_body(), headers=fleet.headers("admin"))
        assert other.status_code == 201, other.text

        clock.now_s += int(second.headers["Retry-After"])
        resumed = client.patch(
            url, headers={**octets, "Upload-Offset": str(half)}, content=data[half:]
        )
        assert resumed.status_code == 204, resumed.text
        assert resumed.headers["Upload-Offset"] == str(len(data))
        assert client.get(url, headers=fleet.headers("device")).json()["state"] == "complete"


def test_two_instances_on_one_redis_count_together(settings: Settings, fleet: FleetKeys) -> None:
    """Two app instances with the same cache_url share each key's bucket: a burst of 4 is
    4 requests across both, not 4 on each (the in-process control allows 8); after the refill
    both serve again."""
    burst = 4
    # Redis: both instances see one bucket.
    rates = {"rate_infer_per_s": 1.0, "rate_infer_burst": burst}
    on_redis = with_rates(settings, cache_url=REDIS_URL, **rates)
    in_process = with_rates(settings, cache_url="", **rates)
    clock = FrozenClock()
    with served(on_redis, clock) as a, served(on_redis, clock) as b:
        statuses = [localize(c, fleet.driver).status_code for c in (a, b) * burst]
        assert statuses.count(404) == burst
        assert statuses[:burst] == [404] * burst
        assert all(s == 429 for s in statuses[burst:])
        assert localize(b, fleet.admin).status_code == 404  # another key

        clock.now_s += burst / 1.0  # the refill
        assert localize(a, fleet.driver).status_code == 404
        assert localize(b, fleet.driver).status_code == 404

    # Control: in-process buckets are per instance, so each allows its own burst.
    clock = FrozenClock()
    with served(in_process, clock) as a, served(in_process, clock) as b:
        statuses = [localize(c, fleet.admin).status_code for c in (a, b) * burst]
        assert statuses.count(404) == 2 * burst
        assert_refused(localize(a, fleet.admin))


def test_redis_server_clock(settings: Settings, fleet: FleetKeys) -> None:
    """Without a given clock the Lua script reads the Redis server's TIME: one drive a
    minute with bursts of 2 refuses the third at once, for up to a minute."""
    limited = with_rates(settings, cache_url=REDIS_URL, rate_upload_per_min=1, rate_upload_burst=2)
    with served(limited, None) as client:
        for _ in range(2):
            made = client.post("/v1/drives", json=drive_body(), headers=fleet.headers("device"))
            assert made.status_code == 201, made.text
        refused = client.post("/v1/drives", json=drive_body(), headers=fleet.headers("device"))
        assert assert_refused(refused) <= 60
        # A request the limit does not cover is still served.
        assert client.get("/v1/drives", headers=fleet.headers("device")).status_code == 200


def test_limit_settings() -> None:
    with pytest.raises(ValidationError):
        Settings(rate_infer_per_s=-1)
    with pytest.raises(ValidationError):
        Settings(rate_upload_burst=0)
    # 0 turns a kind off: a thousand requests at one instant all pass.
    clock = FrozenClock()
    limiter = RateLimiter(Settings(rate_infer_per_s=0), clock)
    assert all(limiter.wait_s(RateKind.infer, "k") == 0 for _ in range(1000))


def test_openapi_declares_429_where_limited() -> None:
    doc = create_app(Settings()).openapi()
    limited = {
        ("post", "/v1/drives"),
        ("post", "/v1/uploads"),
        ("patch", "/v1/uploads/{upload_id}"),
        ("post", "/v1/localize"),
        ("post", "/v1/navigate"),
    }
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            has_429 = "429" in op["responses"]
            assert has_429 == ((method, path) in limited), (method, path)
            if has_429:
                assert "Retry-After" in op["responses"]["429"]["headers"]
