"""Physics-informed training: Adam on the residual loss over samples of the state and input boxes, no data.

The best model (lowest test loss) is what is kept: at the end, after a non-finite loss, or when
the user presses Ctrl-C, so an interrupted run still leaves a usable model file and its curves.
With a checkpoint file, the whole training state (weights, Adam moments, learning-rate schedule,
random generator, best model, history) is saved every few epochs and at an interruption, as JSON
and safetensors (`checkpoint.py`: nothing is unpickled), and `resume` continues from it as if the
run had not stopped. `initial` starts a new run (fresh Adam state and learning-rate schedule) from
a trained model's weights instead of a random draw: a warm restart, for when a finished run's
schedule has decayed too far. Runs are reproducible for a given seed, device and thread count.

`time_limit_s` stops a run after the epoch that passes the budget (counted from the call), keeping
the best model and writing the checkpoint, as an interruption does; `state_ranges` and
`input_ranges` sample a field or an input over another interval than the plant's bounds (the
network's scaling stays the plant's box).
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import ConfigDict, Field

from ..errors import ConfigError, ExistingOutputError, TrainingError
from ..safe_writes import write_figure, write_text
from ..status import TrainingEnd
from .checkpoint import load_checkpoint, save_checkpoint
from .device import torch_device
from .physics_loss import SamplingRanges


class TrainingConfig(SamplingRanges):
    model_config = ConfigDict(extra="forbid")

    samples: int = Field(100_000, ge=2, description="samples of the state and input boxes")
    sampling: Literal["uniform", "level-mix"] = Field(
        "uniform",
        description="uniform over the boxes (the paper's), or mixed with flat profiles (physics_loss.level_mix_samples)",
    )
    trajectory_fraction: float = Field(
        0.0,
        ge=0,
        le=1,
        description="share of the samples whose states are instead reached by the mechanistic model "
        "from the initial state under random inputs (validation.reachable_states); their inputs stay uniform",
    )
    test_fraction: float = Field(
        0.1, gt=0, lt=1, description="held out, never trained on; picks the best epoch"
    )
    epochs: int = Field(1000, ge=1)
    batch_size: int = Field(1000, ge=1)
    lr: float = Field(0.01, gt=0, description="initial Adam learning rate")
    lr_decay: float = Field(0.7, gt=0, le=1, description="learning-rate factor every lr_step epochs")
    lr_step: int = Field(100, ge=1)
    seed: int = 0
    device: str = "cpu"
    dtype: Literal["float64", "float32"] = "float64"
    time_limit_s: float | None = Field(
        None,
        gt=0,
        description="stop after the epoch that passes this many seconds of the run; the best model is kept",
    )


#: options that may change when a run is resumed from its checkpoint
RESUMABLE = {"epochs", "time_limit_s"}


@dataclass
class TrainingRun:
    network: object  # SurrogateNetwork in float64 on the CPU, with the best weights
    history: list[dict]  # one row per epoch (0: before training): epoch, train_loss, test_loss, lr, time_s
    best_epoch: int
    stop_reason: TrainingEnd
    wall_time_s: float
    init_from: str | None = None  # the model file a warm restart started from (kept across resumes)

    @property
    def best(self) -> dict:
        return self.history[self.best_epoch]


CHECKPOINT_FILE = "checkpoint.json"  # its tensors lie beside it (checkpoint.py)


def _load_checkpoint(path: Path, architecture, config: TrainingConfig, plant) -> tuple[dict, dict]:
    """The saved (info, tensors), refused (with the differing settings named) if they belong to another run."""
    state, tensors = load_checkpoint(path)
    mine = {
        "plant": plant.NAME,
        "architecture": architecture.model_dump(),
        **config.model_dump(mode="json", exclude=RESUMABLE),
    }
    try:
        saved = {
            **TrainingConfig().model_dump(mode="json"),
            **state["config"],
        }  # settings added since the checkpoint take their defaults
        theirs = {
            "plant": state["plant"],
            "architecture": state["architecture"],
            **{k: v for k, v in saved.items() if k not in RESUMABLE},
        }
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"cannot resume from {path}: missing or malformed entry {exc}") from None
    differing = sorted(k for k in mine if mine[k] != theirs.get(k))
    if differing:
        raise ConfigError(
            f"cannot resume from {path}: it was trained with other settings ({', '.join(differing)}); "
            "resume with the same options (only --epochs and --time-limit may change)"
        )
    return state, tensors


def _prefixed(tensors: dict, prefix: str) -> dict:
    """The entries of a flat checkpoint tensor dict under `prefix/`, with the prefix taken off."""
    return {name[len(prefix) + 1 :]: t for name, t in tensors.items() if name.startswith(prefix + "/")}


def _check_settings(config: TrainingConfig, checkpoint, resume: bool, initial) -> int:
    """What a run cannot start with, refused before any work; returns the number of training samples."""
    torch_device(config.device)
    n_train = config.samples - max(1, round(config.samples * config.test_fraction))
    if n_train < 1:
        raise ConfigError(
            f"{config.samples} samples leave none for training after a test fraction of {config.test_fraction}"
        )
    if resume and initial is not None:
        raise ConfigError("a run either resumes its checkpoint or starts from a model's weights, not both")
    if resume and checkpoint is None:
        raise ConfigError("nothing to resume: no checkpoint was given")
    return n_train


def _samples(plant, architecture, config: TrainingConfig, generator, dtype, progress: bool):
    """The run's states and inputs (train and test together): drawn by `config.sampling`, a share of the
    states replaced by ones the mechanistic model reaches. For a horizon network each state comes with
    a sequence of control moves (samples, M, n_inputs), each move uniform over the input box."""
    import torch

    from .physics_loss import SAMPLERS, uniform_inputs
    from .validation import reachable_states

    box = config.box(plant)
    x, u = SAMPLERS[config.sampling](plant, config.samples, generator, dtype, box=box)
    if architecture.kind == "horizon-fnn":
        u = uniform_inputs(plant, (config.samples, architecture.control_horizon), generator, dtype, box=box)
    n_reached = round(config.samples * config.trajectory_fraction)
    if n_reached:
        x[torch.randperm(config.samples, generator=generator)[:n_reached]] = reachable_states(
            plant, n_reached, generator, progress=progress
        ).to(dtype)
    return x, u


class _Training:
    """One run's state, which is what a checkpoint holds: the network, Adam, the learning-rate schedule,
    the sample generator, the history and the best weights so far."""

    def __init__(self, plant, architecture, config: TrainingConfig, network, generator, loss_fn, init_from):
        import torch

        self.plant, self.architecture, self.config = plant, architecture, config
        self.network, self.generator, self.loss_fn = network, generator, loss_fn
        self.optimizer = torch.optim.Adam(network.parameters(), lr=config.lr)
        self.schedule = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=config.lr_step, gamma=config.lr_decay
        )
        self.history: list[dict] = []
        self.best_loss, self.best_state, self.best_epoch, self.elapsed = math.inf, None, 0, 0.0
        self.init_from = init_from
        self.start = 0.0  # perf_counter() at which the run would have started had it never stopped

    def mean_loss(self, xs, us):
        import torch

        size = self.config.batch_size
        with torch.no_grad():
            parts = [
                (self.loss_fn(self.network, xb, ub).item(), len(xb))
                for xb, ub in zip(xs.split(size), us.split(size))
            ]
        return sum(value * n for value, n in parts) / len(xs)

    def restore(self, state: dict, tensors: dict, checkpoint: Path, device) -> None:
        """Continue where the checkpoint (`_load_checkpoint`) left off."""
        try:
            self.network.load_state_dict(_prefixed(tensors, "network"))
            moments = {}
            for name, t in _prefixed(
                tensors, "optimizer"
            ).items():  # "<parameter index>/<step, exp_avg or exp_avg_sq>"
                index, key = name.split("/")
                moments.setdefault(int(index), {})[key] = t
            self.optimizer.load_state_dict(
                {"state": moments, "param_groups": state["optimizer_param_groups"]}
            )
            self.schedule.load_state_dict(state["schedule"])
            self.generator.set_state(tensors["generator"])
            self.history, self.best_loss, self.best_epoch = (
                state["history"],
                state["best_loss"],
                state["best_epoch"],
            )
            self.elapsed, self.init_from = state["elapsed_s"], state["init_from"]
        except (
            KeyError,
            TypeError,
            ValueError,
            RuntimeError,
        ) as exc:  # torch's messages run over several lines
            first_line = str(exc).partition("\n")[0]
            raise ConfigError(
                f"cannot resume from {checkpoint}: its state does not fit this run ({first_line})"
            ) from None
        self.best_state = {k: v.to(device) for k, v in _prefixed(tensors, "best").items()} or None

    def save(self, checkpoint: Path | None) -> None:
        if checkpoint is None:
            return
        adam = self.optimizer.state_dict()
        flat = {
            "generator": self.generator.get_state(),
            **{f"network/{k}": v for k, v in self.network.state_dict().items()},
            **{f"best/{k}": v for k, v in (self.best_state or {}).items()},
            **{f"optimizer/{i}/{k}": v for i, moments in adam["state"].items() for k, v in moments.items()},
        }
        save_checkpoint(
            checkpoint,
            flat,
            {
                "plant": self.plant.NAME,
                "architecture": self.architecture.model_dump(),
                "config": self.config.model_dump(mode="json"),
                "optimizer_param_groups": adam["param_groups"],
                "schedule": self.schedule.state_dict(),
                "history": self.history,
                "best_loss": self.best_loss,
                "best_epoch": self.best_epoch,
                "elapsed_s": time.perf_counter() - self.start,
                "init_from": self.init_from,
            },
        )

    def epoch(self, epoch: int, x_train, u_train, x_test, u_test) -> bool:
        """One pass over the training samples in random mini-batches; False when a loss was not finite."""
        import torch

        total, n_train = 0.0, len(x_train)
        for batch in (
            torch.randperm(n_train, generator=self.generator).to(x_train.device).split(self.config.batch_size)
        ):
            self.optimizer.zero_grad(set_to_none=True)
            loss = self.loss_fn(self.network, x_train[batch], u_train[batch])
            loss.backward()
            self.optimizer.step()
            total += loss.item() * len(batch)
        test_loss = self.mean_loss(x_test, u_test)
        lr = self.optimizer.param_groups[0]["lr"]
        self.schedule.step()
        self.history.append(
            {
                "epoch": epoch,
                "train_loss": total / n_train,
                "test_loss": test_loss,
                "lr": lr,
                "time_s": time.perf_counter() - self.start,
            }
        )
        if not (math.isfinite(test_loss) and math.isfinite(total)):
            return False
        if test_loss < self.best_loss:
            self.best_loss, self.best_epoch = test_loss, epoch
            self.best_state = {k: v.detach().clone() for k, v in self.network.state_dict().items()}
        return True


def train(
    plant,
    architecture,
    config: TrainingConfig,
    progress: bool = False,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    checkpoint_every: int = 10,
    initial=None,
) -> TrainingRun:
    """Train from scratch (or from the weights of `initial`, a `ModelFile` of the same architecture
    and plant), or with `resume` from `checkpoint` (which is written every `checkpoint_every` epochs
    and when the run stops, if given)."""
    import torch

    from ..networks.description import Scaling
    from ..progress import progress_bar
    from .network import new_network
    from .physics_loss import loss_for

    started = time.perf_counter()  # the time limit counts from here: sampling takes part of it
    n_train = _check_settings(config, checkpoint, resume, initial)
    config.box(plant)  # a range naming no field or input is refused before any work
    dtype, device = getattr(torch, config.dtype), torch.device(config.device)
    checkpoint = Path(checkpoint) if checkpoint is not None else None
    if resume:  # before any sampling, so that an unusable checkpoint is refused at once
        state, tensors = _load_checkpoint(checkpoint, architecture, config, plant)

    torch.manual_seed(config.seed)  # weight initialisation
    generator = torch.Generator().manual_seed(config.seed)  # samples and mini-batch order
    x, u = _samples(plant, architecture, config, generator, dtype, progress)
    x_train, u_train = x[:n_train].to(device), u[:n_train].to(device)
    x_test, u_test = x[n_train:].to(device), u[n_train:].to(device)
    scaling = Scaling.from_plant(plant)
    network = new_network(architecture, plant.state_shape, plant.n_inputs, scaling, dtype=dtype).to(device)
    if initial is not None:
        if initial.architecture != architecture:
            raise ConfigError(
                f"cannot start from {initial.path}: its architecture is {initial.architecture.model_dump()}, "
                f"this run's is {architecture.model_dump()}"
            )
        network.load_state_dict(
            {k: torch.from_numpy(v.copy()).to(device, dtype) for k, v in initial.tensors.items()}
        )
    run = _Training(
        plant,
        architecture,
        config,
        network,
        generator,
        loss_for(architecture, plant, dtype, device),
        str(initial.path) if initial is not None else None,
    )
    if resume:
        run.restore(state, tensors, checkpoint, device)
    else:
        run.history = [
            {
                "epoch": 0,
                "train_loss": run.mean_loss(x_train, u_train),
                "test_loss": run.mean_loss(x_test, u_test),
                "lr": config.lr,
                "time_s": 0.0,
            }
        ]  # the initial network, for the curves
    run.start = time.perf_counter() - run.elapsed

    stop_reason, first_epoch = TrainingEnd.COMPLETED, len(run.history)
    bar = progress_bar(
        range(first_epoch, config.epochs + 1),
        desc=f"train {plant.NAME} {architecture.kind}",
        unit="epoch",
        disable=not progress,
        dynamic_ncols=True,
        initial=first_epoch - 1,
        total=config.epochs,
    )
    try:
        for epoch in bar:
            if not run.epoch(epoch, x_train, u_train, x_test, u_test):
                stop_reason = TrainingEnd.NON_FINITE
                break
            last = run.history[-1]
            bar.set_postfix_str(
                f"train {last['train_loss']:.3e} test {last['test_loss']:.3e} best {run.best_loss:.3e} lr {last['lr']:.2e}"
            )
            if epoch % checkpoint_every == 0:
                run.save(checkpoint)
            if (
                config.time_limit_s is not None
                and epoch < config.epochs
                and time.perf_counter() - started >= config.time_limit_s
            ):
                stop_reason = TrainingEnd.TIME_LIMIT
                break
    except KeyboardInterrupt:
        stop_reason = TrainingEnd.INTERRUPTED
    finally:
        bar.close()
    if stop_reason is not TrainingEnd.NON_FINITE:
        run.save(checkpoint)
    if run.best_state is None:
        raise TrainingError(
            f"training {plant.NAME} {architecture.kind} stopped ({stop_reason}) before one epoch gave a finite loss"
        )
    final = new_network(architecture, plant.state_shape, plant.n_inputs, scaling)
    final.load_state_dict({k: v.cpu() for k, v in run.best_state.items()})
    return TrainingRun(
        final.eval(), run.history, run.best_epoch, stop_reason, time.perf_counter() - run.start, run.init_from
    )


def training_outputs(out_dir: str | Path, plant_name: str, surrogate: str) -> dict[str, Path]:
    """What `save_training` writes into `out_dir`: weights, metadata, loss CSV and PNG."""
    from .model_file import model_paths

    stem = Path(out_dir) / f"{plant_name}-{surrogate}"
    weights, metadata = model_paths(stem)
    return {
        "weights": weights,
        "metadata": metadata,
        "csv": stem.with_name(stem.name + "-losses.csv"),
        "png": stem.with_name(stem.name + "-losses.png"),
    }


def save_training(
    run: TrainingRun,
    surrogate: str,
    plant,
    config: TrainingConfig,
    out_dir: str | Path,
    command: str | None = None,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Model files, loss curves (CSV and PNG) under `out_dir`, all named `<plant>-<surrogate>...`
    (`training_outputs`); files already there are replaced only with `overwrite`."""
    import torch

    from .model_file import save_model

    paths = training_outputs(out_dir, plant.NAME, surrogate)
    held = [p.name for p in paths.values() if p.exists()]
    if held and not overwrite:
        raise ExistingOutputError(f"{Path(out_dir)} already holds a trained model ({', '.join(held)})")
    training = {
        **config.model_dump(),
        "epochs_run": len(run.history) - 1,
        "best_epoch": run.best_epoch,
        "stop_reason": run.stop_reason,
        "wall_time_s": round(run.wall_time_s, 1),
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "command": command,
    }
    losses = {"train": run.best["train_loss"], "test": run.best["test_loss"]}
    save_model(paths["metadata"], surrogate, run.network, plant, training, losses)
    title = f"{plant.NAME} {surrogate}: physics-informed loss"
    write_loss_curves(run.history, paths["csv"], paths["png"], title)
    return paths


def write_loss_curves(history: list[dict], csv_path: Path, png_path: Path, title: str) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(history[0]))
    writer.writeheader()
    writer.writerows(history)
    write_text(csv_path, buffer.getvalue())
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    epochs = [row["epoch"] for row in history]
    ax.semilogy(epochs, [row["train_loss"] for row in history], label="train")
    ax.semilogy(epochs, [row["test_loss"] for row in history], label="test", linestyle="--")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean squared normalized residual")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    figure.tight_layout()
    write_figure(figure, png_path)
