"""The training entry point: one loop for every net, single process or DDP under torchrun.

    python -m ml.train --config config.json --out DIR
    torchrun --standalone --nproc_per_node=2 -m ml.train --config config.json --out DIR

A net plugs in as a *task* (`Task`: model, dataset and loss built from the config's
task_options) registered in `TASKS`; the loop owns seeding, data order, DDP, checkpoints and
resume. Under torchrun (WORLD_SIZE set) every process joins a process group (nccl on CUDA, gloo
on CPU) and gradients are averaged by DistributedDataParallel; each process sees its own shard of
every epoch through a DistributedSampler.

Checkpoints (`DIR/checkpoint.pt`, with `DIR/config.json` beside it) are written by rank 0 only,
to a temp name and renamed, so a crash never leaves half a file. Rerunning with the same DIR
resumes from the saved step with the same data order, so 3 + 3 steps equal 6 steps; a config
that differs in anything but the step counts is refused rather than silently mixed. Resuming
on another number of processes works (a job may recover on a smaller machine) but changes the
global batch (batch_size x world size) and the data order from then on; it logs a warning.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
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
RESUMABLE_CHANGES = frozenset({"steps", "checkpoint_every", "log_every", "num_workers"})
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

    def __post_init__(self) -> None:
        _check(self.task in TASKS, f"task {self.task!r}: expected one of {sorted(TASKS)}")
        _check(self.optimizer in OPTIMIZERS, f"optimizer: expected one of {OPTIMIZERS}")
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


# The localizer and navigator register here when they land (name -> factory of options).
TASKS: dict[str, TaskFactory] = {"toy": ToyTask.from_options}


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


def init_distributed() -> DistEnv:
    """Join torchrun's process group when WORLD_SIZE is set; otherwise one local process."""
    if "WORLD_SIZE" not in os.environ:
        cuda = torch.cuda.is_available()
        return DistEnv(device=torch.device("cuda" if cuda else "cpu"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", device_id=device)
    else:
        device = torch.device("cpu")
        dist.init_process_group("gloo")
    return DistEnv(dist.get_rank(), dist.get_world_size(), local_rank, device, distributed=True)


def make_task(config: TrainConfig) -> Task:
    return TASKS[config.task](config.task_options)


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
) -> Path:
    state = {
        "step": step,
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "config": config.to_json(),
        "world_size": env.world_size,
    }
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
) -> int:
    """Load the checkpoint into the bare model (before DDP wraps it); the step to start from."""
    path = out_dir / CHECKPOINT
    if not path.exists():
        return 0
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
    step: int = state["step"]
    return step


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
    while True:
        sampler.set_epoch(epoch)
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


def train(
    config: TrainConfig,
    out_dir: Path,
    env: DistEnv | None = None,
    on_step: StepCallback | None = None,
    dump_weights: bool = False,
) -> Path:
    """Train to `config.steps` (resuming from `out_dir` if it holds a checkpoint).

    `on_step(step, loss)` runs on every rank after each step: a job reports progress from it,
    and cancels by raising. Returns the checkpoint's path.
    """
    env = env or DistEnv()
    out_dir.mkdir(parents=True, exist_ok=True)
    task = make_task(config)
    model = make_model(config, task).to(env.device)
    opt = _make_optimizer(config, model)
    start = step = _resume(out_dir, config, model, opt, env)
    if env.distributed:
        # Every rank has read the checkpoint before rank 0 may overwrite it.
        dist.barrier()
    if start:
        log.info("resuming from step %d", start)
    ddp = _wrap(model, env)
    batches = _batches(task.make_dataset(), config, env, step)
    while step < config.steps:
        loss = task.loss(ddp, _to_device(next(batches), env.device))
        opt.zero_grad(set_to_none=True)
        # Tensor.backward is untyped in torch's stubs; the functional form is typed.
        torch.autograd.backward(loss)
        opt.step()
        step += 1
        if on_step is not None:
            on_step(step, loss.item())
        if env.is_main and config.log_every and step % config.log_every == 0:
            log.info("step %d loss %.6f", step, loss.item())
        if env.is_main and config.checkpoint_every and step % config.checkpoint_every == 0:
            _save_checkpoint(out_dir, config, model, opt, step, env)
    if env.is_main and step > start:
        _save_checkpoint(out_dir, config, model, opt, step, env)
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
    env = init_distributed()
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s rank{env.rank} %(message)s")
    try:
        path = train(config, args.out, env, dump_weights=args.dump_rank_weights)
    finally:
        if env.distributed:
            dist.destroy_process_group()
    if env.is_main:
        print(json.dumps({"checkpoint": str(path), "steps": config.steps}))


if __name__ == "__main__":
    main()
