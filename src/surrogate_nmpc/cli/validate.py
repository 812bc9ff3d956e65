"""`surrogate-nmpc validate-surrogate`: one-step and rollout errors of a surrogate against the
mechanistic model."""

from __future__ import annotations

import json

from .surrogate_options import (
    add_plant_options,
    add_sampling_ranges,
    bound_surrogate,
    given_options,
    sampling_ranges,
)


def add_parser(sub) -> None:
    vp = sub.add_parser(
        "validate-surrogate",
        help="one-step and 40-step rollout errors against the mechanistic model",
        epilog="example: surrogate-nmpc validate-surrogate b1 --surrogate pinn --samples 1000 --rollouts 10",
    )
    vp.add_argument("plant", help="plant name, e.g. b1 or b2")
    vp.add_argument("--surrogate", required=True, help="pinn or picnn")
    add_plant_options(vp)
    vp.add_argument("--model", help="model file (default: the shipped one)")
    vp.add_argument(
        "--allow-config-mismatch",
        action="store_true",
        help="validate a model trained with other physics options of the plant (the surrogate option)",
    )
    add_sampling_ranges(vp, "one-step samples")
    vp.add_argument("--samples", type=int, help="one-step samples (default 10000)")
    vp.add_argument("--rollouts", type=int, help="open-loop rollouts (default 100)")
    vp.add_argument("--seed", type=int, help="default 12345")
    vp.add_argument("--json", action="store_true", help="print one JSON object")
    vp.set_defaults(func=validate)


def validate(args) -> int:
    import torch

    from ..config import validate_options
    from ..surrogates.validation import ValidationConfig, validate

    plant, surrogate = bound_surrogate(args)
    config = validate_options(
        ValidationConfig,
        {**given_options(args, ("samples", "rollouts", "seed")), **sampling_ranges(args)},
        "validation",
    )

    def step(x, u):  # through the public interface, so any registered surrogate can be validated
        return torch.from_numpy(surrogate.predict(x.numpy(), u.numpy()))

    horizon_model = None
    if "horizon-model" in surrogate.PROVIDES:  # its rollouts: one call for the whole horizon
        horizon_model = (
            lambda x0, moves: torch.from_numpy(surrogate.predict_horizon(x0.numpy(), moves.numpy())),
            plant.config.control_horizon,
        )
    report = {
        "surrogate": surrogate.NAME,
        "model": str(surrogate.model_path(plant)),
        **validate(plant, step, config, horizon_model),
    }
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{surrogate.NAME} on plant {plant.NAME} ({report['model']}); errors divided by each field's range")
    rows = ("one_step_rms", "one_step_max", "one_step_residual_rms", "rollout_rms", "rollout_max")
    print("metric".ljust(22) + "".join(f.rjust(12) for f in plant.FIELDS))
    for row in rows:
        print(row.ljust(22) + "".join(f"{report[row][f]:12.3e}" for f in plant.FIELDS))
    steps = report["settings"]["horizon"]
    print(
        f"rollouts: {config.rollouts} of the {report['rollouts_inside_bounds']} (of {report['rollouts_drawn']}) random input "
        f"sequences that kept the mechanistic model inside the state bounds; {steps} steps after {config.warmup} warm-up steps"
        + (f", the inputs held after the {plant.config.control_horizon} moves" if horizon_model else "")
    )
    per_step = report["rollout_rms_per_step"]
    shown = sorted({1, max(1, steps // 2), steps})
    print(
        "rollout_rms by step: "
        + "; ".join(
            f"step {k}: " + ", ".join(f"{f} {per_step[f][k - 1]:.3e}" for f in plant.FIELDS) for k in shown
        )
    )
    return 0
