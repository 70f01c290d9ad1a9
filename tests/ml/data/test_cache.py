"""FileCache: fetched once and reused, bounded in bytes, least recently used evicted first."""

import hashlib
import os
from pathlib import Path

import pytest

from ml.data.cache import CacheError, FileCache


class _Store:
    """A real folder standing in for object storage, counting downloads."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.fetched: list[str] = []

    def put(self, key: str, data: bytes) -> str:
        path = self.root / key
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        return hashlib.sha256(data).hexdigest()

    def fetch(self, key: str, dest: Path) -> None:
        self.fetched.append(key)
        dest.write_bytes((self.root / key).read_bytes())


@pytest.fixture
def store(tmp_path: Path) -> _Store:
    return _Store(tmp_path / "remote")


def _age(path: Path, seconds: float) -> None:
    st = path.stat()
    os.utime(path, (st.st_atime - seconds, st.st_mtime - seconds))


def test_second_get_is_served_locally(tmp_path: Path, store: _Store) -> None:
    sha = store.put("frames/d1/rgb_320x180/00000.u8", b"x" * 1000)
    cache = FileCache(tmp_path / "cache", max_bytes=10_000, fetch=store.fetch)
    first = cache.get("frames/d1/rgb_320x180/00000.u8", sha)
    second = cache.get("frames/d1/rgb_320x180/00000.u8", sha)
    assert first == second and first.read_bytes() == b"x" * 1000
    assert store.fetched == ["frames/d1/rgb_320x180/00000.u8"]
    assert cache.stats().hits == 1 and cache.stats().misses == 1
    # A second cache over the same folder (another worker process) reuses the file too.
    again = FileCache(tmp_path / "cache", max_bytes=10_000, fetch=store.fetch)
    assert again.get("frames/d1/rgb_320x180/00000.u8", sha) == first
    assert len(store.fetched) == 1


def test_new_sha_for_the_same_key_is_fetched_again(tmp_path: Path, store: _Store) -> None:
    cache = FileCache(tmp_path / "cache", max_bytes=10_000, fetch=store.fetch)
    old = cache.get("labels.npz", store.put("labels.npz", b"old"))
    new = cache.get("labels.npz", store.put("labels.npz", b"new"))
    assert old != new and new.read_bytes() == b"new" and old.read_bytes() == b"old"
    assert new.suffix == ".npz"


def test_size_bound_evicts_least_recently_used(tmp_path: Path, store: _Store) -> None:
    shas = {k: store.put(k, k.encode() * 100) for k in ("a.u8", "b.u8", "c.u8", "d.u8")}
    cache = FileCache(tmp_path / "cache", max_bytes=1000, fetch=store.fetch)  # 3 files of 400
    a = cache.get("a.u8", shas["a.u8"])
    _age(a, 30)
    b = cache.get("b.u8", shas["b.u8"])
    _age(b, 20)
    cache.get("a.u8", shas["a.u8"])  # a is used again: b is now the least recent
    c = cache.get("c.u8", shas["c.u8"])
    assert cache.size_bytes() <= 1000
    assert a.exists() and c.exists() and not b.exists()
    assert cache.stats().evicted == 1
    cache.get("b.u8", shas["b.u8"])  # fetched again after its eviction
    assert store.fetched == ["a.u8", "b.u8", "c.u8", "b.u8"]
    assert cache.size_bytes() <= 1000


def test_corrupt_download_is_refused_and_not_kept(tmp_path: Path, store: _Store) -> None:
    store.put("a.u8", b"abc")
    cache = FileCache(tmp_path / "cache", max_bytes=1000, fetch=store.fetch)
    with pytest.raises(CacheError, match="sha256"):
        cache.get("a.u8", "0" * 64)
    assert cache.size_bytes() == 0 and list((tmp_path / "cache").iterdir()) == [
        tmp_path / "cache" / ".lock"
    ]


def test_folder_of_links_and_a_set_too_big(tmp_path: Path, store: _Store) -> None:
    files = {
        "meta.json": ("f/meta.json", store.put("f/meta.json", b"{}")),
        "rgb_64x36/00000.u8": ("f/rgb/0.u8", store.put("f/rgb/0.u8", b"r" * 300)),
    }
    cache = FileCache(tmp_path / "cache", max_bytes=1000, fetch=store.fetch)
    folder = cache.get_folder(files, tmp_path / "frames")
    assert (folder / "rgb_64x36" / "00000.u8").read_bytes() == b"r" * 300
    assert cache.get_folder(files, tmp_path / "frames") == folder
    assert len(store.fetched) == 2
    big = {f"{i}.u8": (f"big/{i}", store.put(f"big/{i}", b"b" * 400)) for i in range(3)}
    with pytest.raises(CacheError, match="max_bytes"):
        cache.get_folder(big, tmp_path / "big")
    assert cache.size_bytes() <= 1000
