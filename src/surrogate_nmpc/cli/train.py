"""`surrogate-nmpc train`: a physics-informed surrogate trained on the plant's residual (no data)."""

from __future__ import annotations

import argparse
import json
import textwrap
from pathlib import Path

from ..errors import ConfigError, ExistingOutputError, UnavailablePluginError
from ..interfaces.component import modules_available
from ..networks.activations import NAMES
from ..output_lock import OutputLock
from ..paths import check_writable_dir
from ..process import set_torch_threads
from ..progress import add_verbosity, logger
from ..status import TrainingEnd
from ..surrogates.neural import NeuralSurrogate
from .exit_status import EXIT_INTERRUPTED
from .surrogate_options import (
    add_plant_options,
    add_sampling_ranges,
    components,
    given_options,
    plant_options,
    sampling_ranges,
)
from .write_rule import add_overwrite

#: hyperparameter flags -> architecture fields (each surrogate accepts those its ARCHITECTURE has)
ARCHITECTURE_FLAGS = ("hidden_layers", "width", "conv_layers", "channels", "kernel_size", "activation")
TRAINING_FLAGS = (
    "samples",
    "sampling",
    "trajectory_fraction",
    "test_fraction",
    "epochs",
    "batch_size",
    "lr",
    "lr_decay",
    "lr_step",
    "seed",
    "device",
    "dtype",
)


#: what `train --quick` sets unless given: a first model in minutes rather than hours (the lr schedule
#: keeps its shape: ten decays over the run, as the defaults' 1000 epochs with a step of 100)
QUICK = {"samples": 10_000, "epochs": 100, "lr_step": 10}

TRAIN_DESCRIPTION = (
    "Train a physics-informed surrogate: the plant's backward-Euler residual is the loss, no data. "
    "The defaults (100000 samples, 1000 epochs) take minutes for Benchmark 1 but hours on 2 CPU cores "
    "for a larger plant: --quick sets "
    + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items())
    + " (explicit flags win), and --time-limit stops at a budget with the best model written."
)


def add_parser(sub) -> None:
    tp = sub.add_parser(
        "train",
        help="train a physics-informed surrogate (the plant's residual is the loss; no data)",
        description=textwrap.fill(TRAIN_DESCRIPTION, 100),
        epilog="example: surrogate-nmpc train b1 --surrogate pinn --quick --out runs/train-b1-pinn",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tp.add_argument("plant", help="plant name, e.g. b1 or b2")
    tp.add_argument("--surrogate", required=True, help="pinn or picnn")
    add_plant_options(tp)
    tp.add_argument(
        "--quick",
        action="store_true",
        help="a quick preset: " + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items()),
    )
    tp.add_argument(
        "--time-limit",
        type=float,
        metavar="SECONDS",
        help="stop after the epoch that passes this budget, keeping the best model and writing it (and the checkpoint)",
    )
    add_sampling_ranges(tp, "training samples")
    tp.add_argument("--samples", type=int, help="samples of the state and input boxes (default 100000)")
    tp.add_argument(
        "--sampling",
        choices=("uniform", "level-mix"),
        help="uniform over the boxes (default, as the paper) or mixed with flat profiles",
    )
    tp.add_argument(
        "--trajectory-fraction",
        type=float,
        help="share of the samples whose states the mechanistic model reaches from the initial state "
        "under random inputs (default 0)",
    )
    tp.add_argument("--test-fraction", type=float, help="held-out share of the samples (default 0.1)")
    tp.add_argument("--epochs", type=int, help="default 1000")
    tp.add_argument("--batch-size", type=int, help="default 1000")
    tp.add_argument("--lr", type=float, help="initial Adam learning rate (default 0.01)")
    tp.add_argument(
        "--lr-decay", type=float, help="learning-rate factor every --lr-step epochs (default 0.7)"
    )
    tp.add_argument("--lr-step", type=int, help="default 100")
    tp.add_argument("--seed", type=int, help="default 0")
    tp.add_argument("--device", help="cpu (default) or cuda")
    tp.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        help="training precision (default float64; files are float64)",
    )
    tp.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    tp.add_argument(
        "--hidden-layers", type=int, help="pinn: dense hidden layers (default 6; a list --width implies it)"
    )
    tp.add_argument(
        "--width",
        metavar="N[,N...]",
        help="pinn: neurons per hidden layer, or one per layer comma-separated, e.g. 24,16 (default 24)",
    )
    tp.add_argument(
        "--conv-layers", type=int, help="picnn: Conv1d layers (default 2; a list --channels implies it)"
    )
    tp.add_argument(
        "--channels",
        metavar="N[,N...]",
        help="picnn: channels per conv layer, or one per layer comma-separated, e.g. 16,8 (default 32)",
    )
    tp.add_argument("--kernel-size", type=int, help="picnn: kernel size (default 4)")
    tp.add_argument("--activation", choices=NAMES, help="default tanh")
    tp.add_argument("--out", help="output folder (default runs/train-<plant>-<surrogate>)")
    tp.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its checkpoint (same options; --epochs may grow)",
    )
    add_overwrite(tp, "start afresh in an --out that holds a training run or a trained model, replacing them")
    tp.add_argument(
        "--init-from",
        metavar="MODEL",
        help="start from this model's weights (same architecture and plant; its physics options may differ) "
        "with a new schedule: a warm restart",
    )
    tp.add_argument(
        "--checkpoint-every",
        type=int,
        default=10,
        metavar="EPOCHS",
        help="write <out>/checkpoint.json (and its tensors) this often, and when stopped (default 10)",
    )
    add_verbosity(tp, "no progress; only warnings and errors on stderr")
    tp.set_defaults(func=train)


#: architecture flags that take one size or a comma-separated list of one per layer
SIZE_FLAGS = ("width", "channels")


def _sizes(text: str, flag: str) -> int | list[int]:
    """`24` -> 24, `24,16` -> [24, 16]; anything else a one-line ConfigError naming the flag."""
    parts = [p.strip() for p in text.split(",")]
    if not all(p.isascii() and p.isdigit() and int(p) >= 1 for p in parts):
        raise ConfigError(
            f"{flag} {text!r}: give a positive integer, or comma-separated positive integers (one per layer, e.g. 24,16)"
        )
    return int(parts[0]) if len(parts) == 1 else [int(p) for p in parts]


def _architecture_options(args) -> dict:
    options = given_options(args, ARCHITECTURE_FLAGS)
    for name in SIZE_FLAGS:
        if name in options:
            options[name] = _sizes(options[name], f"--{name.replace('_', '-')}")
    return options


def _flag_value(value) -> str:
    """A value as its flag takes it back: a list of sizes comma-separated."""
    return ",".join(str(v) for v in value) if isinstance(value, list) else str(value)


def train(args) -> int:
    from ..config import validate_options
    from ..interrupts import interrupt_on_signals
    from ..surrogates.training import CHECKPOINT_FILE, TrainingConfig, save_training, train, training_outputs

    if not modules_available("matplotlib"):
        raise UnavailablePluginError(
            "train needs matplotlib for its loss curves: pip install 'surrogate-nmpc[train]'"
        )
    plant, cls = components(args)
    if not issubclass(cls, NeuralSurrogate):
        raise ConfigError(f"surrogate {cls.NAME!r} is not a network this command can train")
    architecture = validate_options(
        cls.ARCHITECTURE,
        {**cls.plant_architecture(plant), **_architecture_options(args)},
        f"{cls.NAME} architecture",
    )
    given = given_options(args, TRAINING_FLAGS)
    preset = {k: v for k, v in QUICK.items() if k not in given} if args.quick else {}
    config = validate_options(
        TrainingConfig,
        {
            **preset,
            **given,
            **sampling_ranges(args),
            **({"time_limit_s": args.time_limit} if args.time_limit is not None else {}),
        },
        "training",
    )
    if args.threads is not None and args.threads < 1:
        raise ConfigError(
            f"--threads {args.threads}: torch needs at least 1 thread (leave it out for torch's choice)"
        )
    set_torch_threads(args.threads)
    out = check_writable_dir(args.out or Path("runs") / f"train-{plant.NAME}-{cls.NAME}", "--out")
    initial = None
    if args.init_from:
        from ..surrogates.model_file import read_model

        initial = read_model(args.init_from)
        initial.check_matches(cls.NAME, plant, allow_config_mismatch=True)  # only a starting point
    say = logger.info
    if preset:
        say("--quick: " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in preset.items()))
    checkpoint = out / CHECKPOINT_FILE
    if args.resume and args.overwrite:
        raise ConfigError(
            "--resume continues the training in --out and --overwrite replaces it: give one of them"
        )
    # one trainer per folder: two would write over each other's checkpoint
    with OutputLock(out, "training folder"):
        outputs = (checkpoint, *training_outputs(out, plant.NAME, cls.NAME).values())
        held = [p.name for p in outputs if p.exists()]
        if held and not (args.resume or args.overwrite):
            raise ExistingOutputError(
                f"{out} already holds a training run ({', '.join(held)})", resume="continue it"
            )
        with interrupt_on_signals():  # SIGTERM, too, ends with the best model and a checkpoint written
            run = train(
                plant,
                architecture,
                config,
                progress=not args.quiet,
                checkpoint=checkpoint,
                resume=args.resume,
                checkpoint_every=args.checkpoint_every,
                initial=initial,
            )
        implied = set(cls.plant_architecture(plant))  # given by the plant's options on the command line
        command = _command(
            plant, cls.NAME, plant_options(args.set), architecture, config, run.init_from, implied
        )
        paths = save_training(run, cls.NAME, plant, config, out, command=command, overwrite=True)
    best = run.best
    say(
        f"{run.stop_reason} after {len(run.history) - 1} epochs in {run.wall_time_s:.1f} s; best epoch {run.best_epoch}: "
        f"train loss {best['train_loss']:.3e}, test loss {best['test_loss']:.3e}"
    )
    say(f"wrote {paths['metadata']}, {paths['weights']}, {paths['csv']}, {paths['png']}")
    return EXIT_INTERRUPTED if run.stop_reason is TrainingEnd.INTERRUPTED else 0


def _command(
    plant, surrogate: str, plant_options: dict, architecture, config, init_from, implied=frozenset()
) -> str:
    """The `train` command line that gives this run again, every setting spelled out (the architecture's
    `implied` fields come from the plant's options)."""
    words = [f"surrogate-nmpc train {plant.NAME} --surrogate {surrogate}"]
    words += [f"--set plant.options.{k}={json.dumps(v)}" for k, v in plant_options.items()]
    settings = {**architecture.model_dump(exclude={"kind", *implied}), **config.model_dump()}
    for flag, key in (("--state-range", "state_ranges"), ("--input-range", "input_ranges")):
        words += [f"{flag} {name}={lo!r},{hi!r}" for name, (lo, hi) in settings.pop(key).items()]
    limit = settings.pop("time_limit_s")
    words += [f"--{k.replace('_', '-')} {_flag_value(v)}" for k, v in settings.items()]
    if limit is not None:
        words.append(f"--time-limit {limit!r}")
    if init_from:  # also when a warm restart was resumed: the model's weights came from there
        words.append(f"--init-from {init_from}")
    return " ".join(words)
