"""The training entry point: one loop for every net, single process or DDP under torchrun.

    python -m ml.train --config config.json --out DIR
    torchrun --standalone --nproc_per_node=2 -m ml.train --config config.json --out DIR

A net plugs in as a *task* (`Task`: model, dataset and loss built from the config's
task_options) registered in `TASKS` by name as "module:factory", imported only when a run asks
for it (so `ml.train` does not import every net); the loop owns seeding, data order, DDP,
checkpoints and resume, progress reports and an optional wall-clock budget. Under torchrun
(WORLD_SIZE set) every process joins a process group (nccl on CUDA, gloo on CPU) and
gradients are averaged by DistributedDataParallel; each process sees its own shard of every
epoch through a DistributedSampler.

Checkpoints (`DIR/checkpoint.pt`, with `DIR/config.json` beside it) are written by rank 0 only,
to a temp name and renamed, so a crash never leaves half a file. Rerunning with the same DIR
resumes from the saved step with the same data order, so 3 + 3 steps equal 6 steps; a config
that differs in anything but the step counts is refused rather than silently mixed. Resuming
on another number of processes works (a job may recover on a smaller machine) but changes the
global batch (batch_size x world size) and the data order from then on; it logs a warning.
The checkpoint also holds torch's RNG states (dropout draws), so a resumed run continues the
same random stream; a dataset with `set_epoch(epoch)` (augmentation seeded per epoch) is told
each epoch as the sampler is.

`budget_s` > 0 stops training once that much wall time (summed over resumed runs) has passed,
at a step boundary, with a checkpoint: the step reached is the checkpoint's `step`. It is a
deliberate exception to reproducibility (how far a run gets depends on the machine), for
benches that give every method the same time.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any, Protocol

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, TensorDataset

log = logging.getLogger("ml.train")

Batch = tuple[torch.Tensor, ...]
OptionValue = str | int | float | bool
CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
OPTIMIZERS = ("adamw", "sgd")
# Changing these between runs does not change the maths, so resume accepts them.
RESUMABLE_CHANGES = frozenset(
    {"steps", "checkpoint_every", "log_every", "num_workers", "device", "budget_s"}
)
DEVICES = ("auto", "cpu", "cuda")
CPU = torch.device("cpu")


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class TrainConfig:
    """One run's loop settings; saved next to every checkpoint. `batch_size` is per process."""

    task: str = "toy"
    task_options: Mapping[str, OptionValue] = field(default_factory=dict)
    steps: int = 100
    batch_size: int = 32
    optimizer: str = "adamw"
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0
    checkpoint_every: int = 0
    log_every: int = 10
    num_workers: int = 0
    device: str = "auto"  # auto: cuda when available, else cpu
    budget_s: float = 0.0  # wall-clock budget of the whole run; 0: none

    def __post_init__(self) -> None:
        _check(self.task in TASKS, f"task {self.task!r}: expected one of {sorted(TASKS)}")
        _check(self.optimizer in OPTIMIZERS, f"optimizer: expected one of {OPTIMIZERS}")
        _check(self.device in DEVICES, f"device: expected one of {DEVICES}")
        _check(_is_number(self.budget_s) and self.budget_s >= 0, "budget_s: expected >= 0")
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1, f"{name}: expected an integer >= 1")
        for name in ("seed", "checkpoint_every", "log_every", "num_workers"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 0, f"{name}: expected an integer >= 0")
        _check(_is_number(self.lr) and self.lr > 0, "lr: expected a number > 0")
        _check(_is_number(self.weight_decay) and self.weight_decay >= 0, "weight_decay: >= 0")
        _check(isinstance(self.task_options, Mapping), "task_options: expected an object")
        for key, value in self.task_options.items():
            _check(isinstance(value, OptionValue), f"task_options.{key}: expected a scalar")
        # A frozen dataclass only freezes its attributes; freeze the options mapping too.
        object.__setattr__(self, "task_options", MappingProxyType(dict(self.task_options)))

    def to_json(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in fields(self)}
        data["task_options"] = dict(self.task_options)
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TrainConfig:
        unknown = set(data) - {f.name for f in fields(cls)}
        _check(not unknown, f"unknown config keys: {sorted(unknown)}")
        return cls(**data)

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        return cls.from_json(json.loads(path.read_text()))


class Task(Protocol):
    """What a net brings to the loop. Built once per process, after the run's seed is set."""

    def make_model(self) -> nn.Module: ...
    def make_dataset(self) -> Dataset[Batch]: ...
    def loss(self, model: nn.Module, batch: Batch) -> torch.Tensor: ...


TaskFactory = Callable[[Mapping[str, OptionValue]], Task]


@dataclass(frozen=True)
class ToyTask:
    """A tiny MLP regressing a fixed random function: exercises the mechanism, not a net."""

    in_dim: int = 8
    hidden: int = 32
    out_dim: int = 2
    samples: int = 512
    data_seed: int = 1234

    def __post_init__(self) -> None:
        for name in ("in_dim", "hidden", "out_dim", "samples"):
            value = getattr(self, name)
            _check(_is_int(value) and value >= 1, f"task_options.{name}: expected an integer >= 1")
        _check(_is_int(self.data_seed), "task_options.data_seed: expected an integer")

    @classmethod
    def from_options(cls, options: Mapping[str, OptionValue]) -> ToyTask:
        unknown = set(options) - {f.name for f in fields(cls)}
        _check(not unknown, f"unknown task_options for toy: {sorted(unknown)}")
        return cls(**options)  # type: ignore[arg-type]  # values are checked in __post_init__

    def make_model(self) -> nn.Module:
        return nn.Sequential(
            nn.Linear(self.in_dim, self.hidden), nn.Tanh(), nn.Linear(self.hidden, self.out_dim)
        )

    def make_dataset(self) -> Dataset[Batch]:
        # Its own generator: the data never depends on the run's seed or on the rank.
        gen = torch.Generator().manual_seed(self.data_seed)
        x = torch.randn(self.samples, self.in_dim, generator=gen)
        w = torch.randn(self.in_dim, self.out_dim, generator=gen)
        y = torch.tanh(x @ w) + 0.01 * torch.randn(self.samples, self.out_dim, generator=gen)
        return TensorDataset(x, y)

    def loss(self, model: nn.Module, batch: Batch) -> torch.Tensor:
        x, y = batch
        return nn.functional.mse_loss(model(x), y)


# name -> "module:attribute.path" of a TaskFactory, imported on first use (resolve_task).
TASKS: dict[str, str] = {
    "toy": "ml.train:ToyTask.from_options",
    "localizer": "ml.tasks.localizer:LocalizerTask.from_options",
    "navigator": "ml.tasks.navigator:NavigatorTask.from_options",
}


def register_task(name: str, target: str) -> None:
    """Add a task as "module:factory" (a test's or a plug-in's); the module loads lazily."""
    _check(":" in target, f"task target {target!r}: expected 'module:factory'")
    TASKS[name] = target


def resolve_task(name: str) -> TaskFactory:
    """Import the task's module and return its factory."""
    _check(name in TASKS, f"task {name!r}: expected one of {sorted(TASKS)}")
    module_name, _, attr_path = TASKS[name].partition(":")
    obj: Any = importlib.import_module(module_name)
    for attr in attr_path.split("."):
        obj = getattr(obj, attr)
    factory: TaskFactory = obj
    return factory


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """ "auto": cuda when available, else cpu. "cuda" without a GPU is an error rather than a
    silent fallback to a far slower run."""
    _check(name in DEVICES, f"device: expected one of {DEVICES}")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        _check(torch.cuda.is_available(), "device cuda: no CUDA device is available")
        return torch.device("cuda", local_rank)
    return CPU


@dataclass(frozen=True)
class DistEnv:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = CPU
    distributed: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_name: str = "auto") -> DistEnv:
    """Join torchrun's process group when WORLD_SIZE is set; otherwise one local process."""
    if "WORLD_SIZE" not in os.environ:
        return DistEnv(device=resolve_device(device_name))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_name, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", device_id=device)
    else:
        dist.init_process_group("gloo")
    return DistEnv(dist.get_rank(), dist.get_world_size(), local_rank, device, distributed=True)


def make_task(config: TrainConfig) -> Task:
    return resolve_task(config.task)(config.task_options)


def make_model(config: TrainConfig, task: Task) -> nn.Module:
    """The initial weights: seeded, so every rank (and every rerun) starts from the same ones."""
    torch.manual_seed(config.seed)
    return task.make_model()


def _make_optimizer(config: TrainConfig, model: nn.Module) -> torch.optim.Optimizer:
    if config.optimizer == "sgd":
        return torch.optim.SGD(
            model.parameters(), lr=config.lr, momentum=0.9, weight_decay=config.weight_decay
        )
    return torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)


def _atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _save_checkpoint(
    out_dir: Path,
    config: TrainConfig,
    model: nn.Module,
    opt: torch.optim.Optimizer,
    step: int,
    env: DistEnv,
    train_s: float,
) -> Path:
    state = {
        "step": step,
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "config": config.to_json(),
        "world_size": env.world_size,
        "train_s": train_s,
        "rng": torch.get_rng_state(),
    }
    if env.device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(env.device)
    path = out_dir / CHECKPOINT
    _atomic_write(out_dir / CONFIG, lambda p: p.write_text(json.dumps(config.to_json(), indent=2)))
    _atomic_write(path, lambda p: torch.save(state, p))
    return path


def _check_resumable(saved: Mapping[str, Any], config: TrainConfig) -> None:
    current = config.to_json()
    changed = sorted(k for k in current.keys() | saved.keys() if current.get(k) != saved.get(k))
    refused = [k for k in changed if k not in RESUMABLE_CHANGES]
    _check(
        not refused,
        f"the checkpoint was trained with a different {refused}: use a new --out directory",
    )


def _resume(
    out_dir: Path, config: TrainConfig, model: nn.Module, opt: torch.optim.Optimizer, env: DistEnv
) -> tuple[int, float]:
    """Load the checkpoint into the bare model (before DDP wraps it): (step, train_s so far)."""
    path = out_dir / CHECKPOINT
    if not path.exists():
        return 0, 0.0
    state = torch.load(path, map_location=env.device, weights_only=True)
    _check_resumable(state["config"], config)
    if state["world_size"] != env.world_size:
        # Allowed, so a job can recover on a smaller machine, but the global batch changes.
        log.warning(
            "resuming %d-process training on %d processes: global batch %d -> %d",
            state["world_size"],
            env.world_size,
            state["world_size"] * config.batch_size,
            env.world_size * config.batch_size,
        )
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    if "rng" in state:
        torch.set_rng_state(state["rng"])
    if "cuda_rng" in state and env.device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda_rng"], env.device)
    step: int = state["step"]
    return step, float(state.get("train_s", 0.0))


def _sampler(dataset: Dataset[Batch], config: TrainConfig, env: DistEnv) -> DistributedSampler[int]:
    # A DistributedSampler with one replica is a seeded shuffle: one data order for both modes.
    sampler: DistributedSampler[int] = DistributedSampler(
        dataset, num_replicas=env.world_size, rank=env.rank, shuffle=True, seed=config.seed
    )
    _check(
        len(sampler) >= config.batch_size,
        f"batch_size {config.batch_size} exceeds the {len(sampler)} samples each process gets",
    )
    return sampler


def _batches(
    dataset: Dataset[Batch], config: TrainConfig, env: DistEnv, start_step: int
) -> Iterator[Batch]:
    """Endless batches in a fixed order by (seed, epoch, rank), starting at `start_step`.

    Resuming skips the consumed indices rather than the loaded batches, so a restart does not
    decode the first half of an epoch again. drop_last keeps every rank at the same step count
    (DDP hangs if one rank runs a step the others do not).
    """
    sampler = _sampler(dataset, config, env)
    per_epoch = len(sampler) // config.batch_size
    epoch, skip = divmod(start_step, per_epoch)
    set_epoch = getattr(dataset, "set_epoch", None)
    while True:
        sampler.set_epoch(epoch)
        if callable(set_epoch):
            set_epoch(epoch)
        indices = list(sampler)[skip * config.batch_size :]
        loader = DataLoader(
            dataset,
            batch_size=config.batch_size,
            sampler=indices,
            drop_last=True,
            num_workers=config.num_workers,
        )
        yield from loader
        epoch, skip = epoch + 1, 0


def _to_device(batch: Batch, device: torch.device) -> Batch:
    return tuple(t.to(device, non_blocking=True) for t in batch)


def _wrap(model: nn.Module, env: DistEnv) -> nn.Module:
    if not env.distributed:
        return model
    device_ids = [env.device.index] if env.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=device_ids)


def dump_rank_weights(out_dir: Path, model: nn.Module, env: DistEnv) -> Path:
    """Every rank writes its own weights, so a test can check DDP kept them identical."""
    path = out_dir / f"rank-{env.rank}.weights.pt"
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    _atomic_write(path, lambda p: torch.save(state, p))
    return path


StepCallback = Callable[[int, float], None]


@dataclass(frozen=True)
class Progress:
    """One step's report: epoch (0-based), step of steps, loss, and rates since this call's
    start (steps/s, samples/s over all ranks); train_s sums every resumed run's time."""

    epoch: int
    step: int
    steps: int
    loss: float
    steps_per_s: float
    samples_per_s: float
    train_s: float


ProgressCallback = Callable[[Progress], None]


def _out_of_budget(config: TrainConfig, train_s: float, env: DistEnv) -> bool:
    """Rank 0's clock decides, so every rank stops at the same step (DDP would hang)."""
    if not config.budget_s:
        return False
    over = torch.tensor([float(train_s >= config.budget_s)], device=env.device)
    if env.distributed:
        dist.broadcast(over, src=0)
    return bool(over.item())


def train(
    config: TrainConfig,
    out_dir: Path,
    env: DistEnv | None = None,
    on_step: StepCallback | None = None,
    dump_weights: bool = False,
    on_progress: ProgressCallback | None = None,
) -> Path:
    """Train to `config.steps` (resuming from `out_dir` if it holds a checkpoint), or until
    `config.budget_s` runs out.

    `on_step(step, loss)` and `on_progress(Progress)` run on every rank after each step: a job
    reports progress from them, and cancels by raising. Returns the checkpoint's path.
    """
    env = env or DistEnv(device=resolve_device(config.device))
    out_dir.mkdir(parents=True, exist_ok=True)
    task = make_task(config)
    model = make_model(config, task).to(env.device)
    opt = _make_optimizer(config, model)
    start, before_s = _resume(out_dir, config, model, opt, env)
    step = start
    if env.distributed:
        # Every rank has read the checkpoint before rank 0 may overwrite it.
        dist.barrier()
    if start:
        log.info("resuming from step %d", start)
    ddp = _wrap(model, env)
    dataset = task.make_dataset()
    per_epoch = len(_sampler(dataset, config, env)) // config.batch_size
    batches = _batches(dataset, config, env, step)
    t0 = time.monotonic()
    while step < config.steps and not _out_of_budget(config, before_s + time.monotonic() - t0, env):
        loss = task.loss(ddp, _to_device(next(batches), env.device))
        opt.zero_grad(set_to_none=True)
        # Tensor.backward is untyped in torch's stubs; the functional form is typed.
        torch.autograd.backward(loss)
        opt.step()
        step += 1
        loss_value = loss.item()
        if on_step is not None:
            on_step(step, loss_value)
        if on_progress is not None:
            elapsed = max(time.monotonic() - t0, 1e-9)
            rate = (step - start) / elapsed
            on_progress(
                Progress(
                    epoch=(step - 1) // per_epoch,
                    step=step,
                    steps=config.steps,
                    loss=loss_value,
                    steps_per_s=rate,
                    samples_per_s=rate * config.batch_size * env.world_size,
                    train_s=before_s + elapsed,
                )
            )
        if env.is_main and config.log_every and step % config.log_every == 0:
            log.info("step %d loss %.6f", step, loss_value)
        if env.is_main and config.checkpoint_every and step % config.checkpoint_every == 0:
            train_s = before_s + time.monotonic() - t0
            _save_checkpoint(out_dir, config, model, opt, step, env, train_s)
    if env.is_main and step > start:
        _save_checkpoint(out_dir, config, model, opt, step, env, before_s + time.monotonic() - t0)
    if dump_weights:
        dump_rank_weights(out_dir, model, env)
    if env.distributed:
        # No rank leaves (and tears the group down) before rank 0 has finished writing.
        dist.barrier()
    return out_dir / CHECKPOINT


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m ml.train", description="Train one task (torchrun-aware)."
    )
    parser.add_argument("--config", type=Path, required=True, help="TrainConfig as JSON")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint directory")
    parser.add_argument(
        "--dump-rank-weights",
        action="store_true",
        help="each rank writes rank-<r>.weights.pt at the end (checks DDP kept them equal)",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = _parse_args(argv)
    config = TrainConfig.load(args.config)
    env = init_distributed(config.device)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s rank{env.rank} %(message)s")
    try:
        path = train(config, args.out, env, dump_weights=args.dump_rank_weights)
    finally:
        if env.distributed:
            dist.destroy_process_group()
    if env.is_main:
        step = torch.load(path, map_location="cpu", weights_only=True)["step"]
        print(json.dumps({"checkpoint": str(path), "steps": config.steps, "step": step}))


if __name__ == "__main__":
    main()
