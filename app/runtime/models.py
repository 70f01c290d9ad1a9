"""Model versions loaded once per process for the inference routes (issue 17).

A model version is immutable, so a loaded one is cached by its id; the routes ask the
database which model is active on every request (one indexed query), so a promotion or a
rollback serves the new model from the next request on, in every worker, without a restart.
`ml.infer` (and with it torch or onnxruntime) is imported on first use only: routes never
import torch, and an API that serves no model never loads it.
"""

import collections
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.runtime.maps import LoadedMap
from app.storage import Storage

if TYPE_CHECKING:
    from ml.infer import LoadedLocalizer, LoadedNavigator

# The files inference needs, by the registry's names (app/registry.py).
RUN_FILES = ("checkpoint.pt", "config.json", "serving.json")
ONNX_FILE = "model.onnx"


@dataclass(frozen=True)
class ModelRef:
    """What the cache needs of a model row: id, kind and its files' storage keys."""

    id: str
    kind: str
    files: dict[str, str]  # name -> storage key


class ModelCache:
    """model id -> LoadedLocalizer | LoadedNavigator; least recently used evicted."""

    def __init__(
        self,
        storage: Storage,
        root: Path,
        backend: str = "torch",
        size: int = 4,
        device: str = "cpu",
    ) -> None:
        self.storage, self.root, self.backend, self.size = storage, root, backend, size
        self.device = device  # torch's device (bench/serve.py --device cuda); onnx: the CPU
        self._models: collections.OrderedDict[str, Any] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._loading = threading.Lock()  # one load at a time: a model is ~MBs and seconds

    def localizer(self, ref: ModelRef, model_map: LoadedMap) -> "LoadedLocalizer":
        loaded: LoadedLocalizer = self._get(ref, model_map)
        return loaded

    def navigator(self, ref: ModelRef, model_map: LoadedMap) -> "LoadedNavigator":
        loaded: LoadedNavigator = self._get(ref, model_map)
        return loaded

    def _get(self, ref: ModelRef, model_map: LoadedMap) -> Any:
        with self._lock:
            if ref.id in self._models:
                self._models.move_to_end(ref.id)
                return self._models[ref.id]
        with self._loading:
            with self._lock:
                if ref.id in self._models:
                    return self._models[ref.id]
            loaded = self._load(ref, model_map)
            with self._lock:
                self._models[ref.id] = loaded
                while len(self._models) > self.size:
                    self._models.popitem(last=False)
        return loaded

    def _load(self, ref: ModelRef, model_map: LoadedMap) -> Any:
        from ml import infer

        run_dir = self.root / ref.id
        run_dir.mkdir(parents=True, exist_ok=True)
        # A model without an ONNX export (none could be made) still serves, with torch.
        onnx = self.backend == "onnx" and ONNX_FILE in ref.files
        wanted = [*RUN_FILES, *([ONNX_FILE] if onnx else [])]
        for name in wanted:
            dest = run_dir / name
            if not dest.exists():
                # A unique temp name: workers sharing the data dir may fetch it together.
                tmp = dest.with_name(f".{name}.{uuid.uuid4().hex}.tmp")
                tmp.write_bytes(self.storage.get_bytes(ref.files[name]))
                tmp.replace(dest)
        spec = infer.read_serving_spec(run_dir)
        forward: infer.Forward
        if onnx:
            forward = infer.OnnxForward(run_dir / ONNX_FILE)
        else:
            forward = infer.TorchForward(infer.load_module(run_dir), self.device)
        if ref.kind == "localizer":
            return infer.LoadedLocalizer.build(
                forward, infer.localizer_spec(spec), model_map.road_map
            )
        return infer.LoadedNavigator.build(forward, infer.navigator_spec(spec), model_map.road_map)
