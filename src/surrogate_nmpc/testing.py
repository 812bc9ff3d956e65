"""The checks an installed component must pass (modelled on scikit-learn's `check_estimator`).

`check_component(kind, name)` runs them and returns one `CheckResult` per check; `surrogate-nmpc
check-plugin NAME` prints them; `parametrize_with_checks` makes them pytest cases. pytest is
imported only by that helper and when a `Check` is called as a test, so the checks also run where
pytest is not installed. Different code paths are compared within tolerances, random points come
from a fixed seed, and nothing is timed.

- plant: the physics gives the numpy residuals on torch, CasADi and Pyomo arrays at random states
  inside the bounds; direct-dae's step equations (pyomo.dae's derivatives in place of the plant's upwind
  differences) equal the numpy residuals at random points; the initial state and input lie inside the bounds; setpoints, outputs and
  weights have their shapes; `predict_step` solves the step residual and stays close to `simulate`;
  a short mechanistic closed loop on the default backend has no failed solve.
- surrogate, on every registered plant it binds to: `predict` gives the same states batched and one
  point at a time, and its `description()` reproduces it.
- embedding, backend, transcriber: a short closed loop of the first available combination that
  uses it agrees with the mechanistic reference of the same plant.
"""

from __future__ import annotations

import functools
import importlib.util
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .assembly import PREFERRED_BACKENDS, compatible_combinations
from .config import ExperimentConfig, validate_options
from .errors import ConfigError, PhysicsMismatchError, SurrogateNMPCError, first_line
from .interfaces import KINDS
from .physics.ops import NUMPY_OPS, ops_named
from .transcribers.guard import GUARD_POINTS, stated_on

#: the plant's closed loop predicts at most this far: a short build, yet every block of the NLP is built once,
#: the input held after the single free move included
SHORT_HORIZON = {"prediction_horizon": 2, "control_horizon": 1}
#: the agreement check's loops predict at most this far: far enough that the controller moves the inputs
#: (over 2 steps the move penalty keeps Benchmark 1's at their initial values, whatever the step model)
AGREEMENT_HORIZON = {"prediction_horizon": 10, "control_horizon": 3}
#: closed-loop steps of the plant check and of the agreement check
PLANT_LOOP_STEPS = 3
AGREEMENT_STEPS = 5
#: random points drawn (from `SEED`) for the physics and surrogate checks
N_POINTS = 4
SEED = 0
#: the residuals of another array library, relative to the largest numpy residual
PHYSICS_RTOL = 1e-9
#: a surrogate's batched, unbatched and described predictions, relative to the state ranges
PREDICT_RTOL = 1e-10
#: the relative step residual `predict_step` must reach (the plant's own solver aims at 1e-12)
STEP_RESIDUAL_TOL = 1e-8
#: `predict_step` (backward Euler) against `simulate` over one step, relative to the simulator's change of the
#: state (the built-in plants: 0 to 0.18)
SIMULATOR_TOL = 0.5
#: closed-loop inputs and outputs against the reference, relative to their ranges: the same NLP (mechanistic
#: embedding, the reference's transcription) on another backend, and another step model, whose own error the
#: loops then differ by (on Benchmark 1: the shipped networks 0.006-0.009, single shooting's simulator 0.018);
#: a backend of real-time iterations (one iterate a step by design) is held to the second
SAME_NLP_TOL = 1e-4
OTHER_MODEL_TOL = 5e-2


@dataclass(frozen=True)
class CheckResult:
    """What one check found; `detail` says why it failed or was skipped (and what it measured when it passed)."""

    name: str
    passed: bool | None  # None: skipped
    detail: str = ""

    @property
    def line(self) -> str:
        """`PASS name`, `FAIL name: why` or `SKIP name: why`, as `check-plugin` prints it."""
        label = {True: "PASS", False: "FAIL", None: "SKIP"}[self.passed]
        return f"{label} {self.name}: {self.detail}" if self.detail else f"{label} {self.name}"


class CheckFailed(AssertionError):
    """Raised by a check whose component does not do what it should; the message says what."""


class CheckSkipped(Exception):
    """Raised by a check that cannot run here (a library or a trained model missing); the message says why."""


@dataclass(frozen=True)
class Check:
    """One check of one component: `run()` returns its result, calling it runs it as a pytest test."""

    kind: str
    component: str
    name: str
    function: Callable[[], str | None]

    @property
    def id(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.]+", "-", f"{self.kind}-{self.component}-{self.name}")

    def run(self) -> CheckResult:
        try:
            detail = self.function()
        except CheckSkipped as exc:
            return CheckResult(self.name, None, str(exc))
        except CheckFailed as exc:
            return CheckResult(self.name, False, str(exc))
        except (Exception, SystemExit) as exc:  # the component itself raised: that is its failure
            return CheckResult(self.name, False, _one_line(exc))
        return CheckResult(self.name, True, detail or "")

    def __call__(self) -> None:
        result = self.run()
        if result.passed is None:
            import pytest

            pytest.skip(result.detail)
        if not result.passed:
            raise CheckFailed(result.line)


def _one_line(exc: BaseException) -> str:
    text = first_line(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def component_checks(
    kind: str,
    name: str,
    registry=None,
    plant: str | None = None,
    surrogate: str | None = None,
    options: dict | None = None,
) -> list[Check]:
    """The checks of one registered component, not yet run (an unknown name raises `UnknownPluginError`).

    `plant` limits a surrogate's checks to that plant; `plant` and `surrogate` choose the combination an
    embedding, backend or transcriber is checked in (by default the first one available). `options` are
    a surrogate's own (the `onnx` surrogate needs its `model` file).
    """
    registry = _registry(registry)
    entry = registry.get(kind, name)
    if options and kind != "surrogate":
        raise ConfigError(f"options are given to a surrogate's checks only, not to a {kind}'s")
    allowed = {"plant": (), "surrogate": ("plant",)}.get(kind, ("plant", "surrogate"))
    on = {k: n for k, n in (("plant", plant), ("surrogate", surrogate)) if n is not None}
    for k, n in on.items():
        if k not in allowed:
            choosable = (
                f"only its {' and '.join(allowed)} can be chosen" if allowed else "nothing can be chosen"
            )
            raise ConfigError(f"a {kind} is not checked on a {k}: {choosable}")
        registry.get(k, n)
    if kind == "surrogate":
        config = validate_options(entry.cls.Config, options or {}, "surrogate.options")
        checks = _surrogate_checks(registry, entry, config, **on)
    else:
        maker = _plant_checks if kind == "plant" else functools.partial(_combination_checks, kind=kind)
        checks = maker(registry, entry, **on)
    availability = entry.availability()
    if not availability:
        reason = f"{kind} {name!r} is not available here: {availability.reason}"
        return [Check(c.kind, c.component, c.name, functools.partial(_skip, reason)) for c in checks]
    return checks


def check_component(
    kind: str,
    name: str,
    registry=None,
    plant: str | None = None,
    surrogate: str | None = None,
    options: dict | None = None,
) -> list[CheckResult]:
    """Run every check of one component (see `component_checks`); one that cannot run here is skipped with the reason."""
    return [check.run() for check in component_checks(kind, name, registry, plant, surrogate, options)]


def parametrize_with_checks(
    components, registry=None, plant: str | None = None, surrogate: str | None = None
):
    """A `pytest.mark.parametrize` over the checks of `components`, (kind, name) pairs; the test calls `check()`:

    @parametrize_with_checks([("plant", "cstr-cascade")])
    def test_my_plugin(check):
        check()
    """
    import pytest

    registry = _registry(registry)
    checks = [
        check
        for kind, name in components
        for check in component_checks(kind, name, registry, plant, surrogate)
    ]
    return pytest.mark.parametrize("check", checks, ids=[check.id for check in checks])


def _registry(registry):
    """`registry`, or every installed plugin's components when it is None."""
    if registry is None:
        from .plugins import load_registry

        registry = load_registry()
    return registry


def _skip(reason: str) -> None:
    raise CheckSkipped(reason)


def _require(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        raise CheckSkipped(f"needs {module}")


def _horizon(plant, horizon: dict) -> dict:
    """`horizon`, shortened where the plant's own is shorter."""
    return {key: min(value, getattr(plant.config, key)) for key, value in horizon.items()}


def _random_points(plant, n: int):
    """(x_next, x, u) batches of n points drawn uniformly inside the bounds, always the same ones."""
    rng = np.random.default_rng(SEED)
    lo, hi = plant.state_bounds()
    u_lo, u_hi = plant.input_bounds()
    shape = (n, *plant.state_shape)
    return (
        rng.uniform(lo, hi, shape),
        rng.uniform(lo, hi, shape),
        rng.uniform(u_lo, u_hi, (n, plant.n_inputs)),
    )


def _state_ranges(plant) -> np.ndarray:
    lo, hi = plant.state_bounds()
    return np.maximum(hi - lo, np.finfo(float).tiny)


def _expect_shape(what: str, value, shape) -> np.ndarray:
    value = np.asarray(value, dtype=float)
    if value.shape != tuple(shape):
        raise CheckFailed(f"{what} is shaped {value.shape}, not {tuple(shape)}")
    if not np.all(np.isfinite(value)):
        raise CheckFailed(f"{what} is not finite: {value.tolist()}")
    return value


def _closed_loop(registry, config: dict, steps: int):
    """Build and run `config` for `steps` steps in a scratch folder; the loop and its step records."""
    from . import build

    loop = build(config, registry)
    records = []
    with tempfile.TemporaryDirectory() as out:
        loop.run(out, steps, on_step=records.append)
    return loop, records


def _failed_solves(records) -> str:
    failed = [
        f"step {r.k}: {r.status} ({r.message})" for r in records if r.status not in ("optimal", "acceptable")
    ]
    return "; ".join(failed)


def _combination_id(loop) -> str:
    resolved = loop.experiment.resolved
    return "-".join(resolved[kind]["name"] for kind in KINDS if resolved[kind])


# ---- plants ------------------------------------------------------------------------------------
def _plant_checks(registry, entry) -> list[Check]:
    plant = functools.cache(entry.cls)  # one instance for all checks, made by the first one

    def instantiates():
        plant()

    def bounds():
        p = plant()
        for what, (lo, hi), shape in (
            ("state bounds", p.state_bounds(), p.state_shape),
            ("input bounds", p.input_bounds(), (p.n_inputs,)),
        ):
            lo, hi = _expect_shape(f"lower {what}", lo, shape), _expect_shape(f"upper {what}", hi, shape)
            if np.any(lo > hi):
                raise CheckFailed(
                    f"{what}: a lower bound is above its upper bound at {np.argwhere(lo > hi)[0].tolist()}"
                )
        if len(p.OUTPUT_NODES) != p.n_outputs or any(
            not (0 <= f < len(p.FIELDS) and -p.n_nodes <= v < p.n_nodes) for f, v in p.OUTPUT_NODES
        ):
            raise CheckFailed(
                f"OUTPUT_NODES {p.OUTPUT_NODES} do not name one (field, node) of {p.state_shape} per output {p.OUTPUTS}"
            )

    def initial_point():
        p = plant()
        for what, value, (lo, hi), names in (
            ("initial state", p.initial_state(), p.state_bounds(), None),
            ("initial input", p.initial_input(), p.input_bounds(), p.INPUTS),
        ):
            value = _expect_shape(what, value, np.shape(lo))
            for side, outside, bound in (
                ("below its lower", value < lo, lo),
                ("above its upper", value > hi, hi),
            ):
                if np.any(outside):
                    index = tuple(np.argwhere(outside)[0])
                    where = names[index[0]] if names else f"{p.FIELDS[index[0]]} at node {index[1]}"
                    raise CheckFailed(
                        f"{what}: {where} = {value[index]:.6g} is {side} bound {bound[index]:.6g}"
                    )

    def setpoints():
        p = plant()
        for k in range(p.config.n_steps):
            _expect_shape(f"setpoint({k})", p.setpoint(k), (p.n_outputs,))
        _expect_shape("outputs(initial state)", p.outputs(p.initial_state()), (p.n_outputs,))

    def weights():
        p = plant()
        _expect_shape("output_weights()", p.output_weights(), (p.n_outputs,))
        _expect_shape("input_move_weights()", p.input_move_weights(), (p.n_inputs,))

    def physics(library: str, residuals):
        def check():
            _require(library)
            p = plant()
            points = _random_points(p, N_POINTS)
            reference = _expect_shape(
                "the numpy residual at random states inside the bounds",
                p.step_residual(*points, NUMPY_OPS),
                (N_POINTS, *p.state_shape),
            )
            got = np.asarray(residuals(p, *points), dtype=float)
            if got.shape != reference.shape:
                raise CheckFailed(
                    f"the {library} residual is shaped {got.shape}, the numpy one {reference.shape}"
                )
            scale = max(np.abs(reference).max(), np.finfo(float).tiny)
            worst = np.abs(got - reference).max() / scale
            if not worst <= PHYSICS_RTOL:
                index = tuple(int(i) for i in np.unravel_index(np.argmax(np.abs(got - reference)), got.shape))
                raise CheckFailed(
                    f"at {N_POINTS} random states the {library} residual differs from numpy's by {worst:.3g} "
                    f"of the largest residual (tolerance {PHYSICS_RTOL:g}); most at point, field, node {list(index)}: "
                    f"{got[index]:.10g} against {reference[index]:.10g}"
                )
            return f"largest difference {worst:.2g} of the largest residual"

        return check

    def dae_statement():
        _require("pyomo")
        from .errors import IncompatibleCombinationError
        from .interfaces.plant import Plant
        from .transcribers.dae import check_dae_statement

        p = plant()
        if type(p).accumulation is not Plant.accumulation:
            raise CheckSkipped("direct-dae does not apply: the plant has its own accumulation")
        try:
            worst = check_dae_statement(p)
        except IncompatibleCombinationError as exc:
            raise CheckSkipped(f"direct-dae does not apply: {_one_line(exc)}") from None
        except PhysicsMismatchError as exc:
            raise CheckFailed(str(exc)) from None
        return f"largest difference {worst:.2g} of a field's largest residual at {GUARD_POINTS} random points"

    def predicted_step():
        """The plant, its initial state, an input moved 5 % of its range from the initial one (away from the nearer
        bound, so that the state moves) and predict_step's next state."""
        p = plant()
        u_lo, u_hi = p.input_bounds()
        u0, move = p.initial_input(), 0.05 * (u_hi - u_lo)
        x, u = p.initial_state(), np.where(u0 + move <= u_hi, u0 + move, u0 - move)
        return p, x, u, _expect_shape("predict_step", p.predict_step(x, u), p.state_shape)

    def predict_step_solves():
        p, x, u, x_next = predicted_step()
        scale = np.maximum(np.abs(p.accumulation(x, u, NUMPY_OPS)), 1e-12) / p.config.dt
        worst = np.abs(p.step_residual(x_next, x, u, NUMPY_OPS) / scale).max()
        if not worst <= STEP_RESIDUAL_TOL:
            raise CheckFailed(
                f"the step residual at predict_step's state is {worst:.3g} of the accumulated quantity "
                f"per step (tolerance {STEP_RESIDUAL_TOL:g}): the NLP's step model is another one"
            )
        return f"relative step residual {worst:.2g}"

    def predict_step_agrees():
        p, x, u, x_next = predicted_step()
        simulated = _expect_shape("simulate", p.simulate(x, u), p.state_shape)
        ranges = _state_ranges(p)
        change, difference = (
            np.linalg.norm((simulated - x) / ranges),
            np.linalg.norm((x_next - simulated) / ranges),
        )
        ratio = difference / change if change > 0 else (0.0 if difference == 0 else np.inf)
        if not ratio <= SIMULATOR_TOL:
            raise CheckFailed(
                f"one step from the initial state, predict_step and simulate differ by {ratio:.3g} of the "
                f"simulator's change of the state (tolerance {SIMULATOR_TOL:g}; norms relative to the state ranges)"
            )
        return f"they differ by {ratio:.2g} of the simulator's change of the state"

    def closed_loop():
        p = plant()
        loop, records = _closed_loop(
            registry, {"plant": {"name": entry.name, "options": _horizon(p, SHORT_HORIZON)}}, PLANT_LOOP_STEPS
        )
        failed = _failed_solves(records)
        if failed:
            raise CheckFailed(f"{_combination_id(loop)}: {failed}")
        return f"{_combination_id(loop)}, {len(records)} steps"

    checks = {
        "instantiates with its default options": instantiates,
        "bounds are finite and have the plant's shapes": bounds,
        "initial state and input lie inside the bounds": initial_point,
        "setpoint schedule has the output shape": setpoints,
        "weights have the output and input shapes": weights,
        "physics agrees on torch arrays": physics("torch", _torch_residuals),
        "physics agrees on casadi arrays": physics("casadi", _casadi_residuals),
        "physics agrees on pyomo arrays": physics("pyomo", _pyomo_residuals),
        "direct-dae's step equations agree with step_residual": dae_statement,
        "predict_step solves the step residual": predict_step_solves,
        "predict_step agrees with the simulator": predict_step_agrees,
        "short mechanistic closed loop has no failed solve": closed_loop,
    }
    return [Check("plant", entry.name, name, fn) for name, fn in checks.items()]


def _torch_residuals(plant, x_next, x, u):
    import torch

    return (
        plant.step_residual(*(torch.tensor(a, dtype=torch.float64) for a in (x_next, x, u))).detach().numpy()
    )


def _casadi_residuals(plant, x_next, x, u):
    """The residual traced once on SX symbols, evaluated at each point."""
    stated = stated_on(plant, ops_named("casadi"))
    return np.stack([stated(*point) for point in zip(x_next, x, u)])


def _pyomo_residuals(plant, x_next, x, u):
    """The residual written once on Pyomo variables, evaluated with the variables set to each point."""
    stated = stated_on(plant, ops_named("pyomo"))
    return np.stack([stated(*point) for point in zip(x_next, x, u)])


# ---- surrogates --------------------------------------------------------------------------------
def _bind_detail(record: dict) -> str:
    """What a surrogate's bind measured, for its check line: the one-step error against the plant per
    field and the reading's agreement with what it was read from."""
    parts = []
    if plant := record.get("plant"):
        errors = ", ".join(f"{field} {value:.2g}" for field, value in plant["rms_of_range"].items())
        parts.append(f"one-step error against the plant (RMS of each field's range) {errors}")
    if (reading := record.get("reading")) and reading.get("against"):
        parts.append(
            f"reading against {reading['against']} {reading['largest_gap_of_range']:.2g} of the range"
        )
    return "; ".join(parts)


def _surrogate_checks(registry, entry, config, plant: str | None = None) -> list[Check]:
    plants = [plant] if plant else registry.names("plant")

    @functools.cache
    def bound(plant_name: str):
        """(surrogate, plant) bound, or the library's reason why it does not bind."""
        plant = registry.get("plant", plant_name).cls()
        surrogate = entry.cls(config)
        try:
            surrogate.bind(plant)
        except SurrogateNMPCError as exc:
            return _one_line(exc)
        return surrogate, plant

    def bound_or_skip(plant_name: str):
        result = bound(plant_name)
        if isinstance(result, str):
            raise CheckSkipped(f"does not bind to {plant_name}")
        return result

    def binds(plant_name: str):
        result = bound(plant_name)
        if isinstance(result, str):
            raise CheckSkipped(result)
        return _bind_detail(result[0].bind_record())

    def batched(plant_name: str):
        surrogate, plant = bound_or_skip(plant_name)
        _, x, u = _random_points(plant, N_POINTS)
        together = _expect_shape("predict on a batch", surrogate.predict(x, u), x.shape)
        alone = np.stack(
            [
                _expect_shape("predict on one point", surrogate.predict(xi, ui), plant.state_shape)
                for xi, ui in zip(x, u)
            ]
        )
        worst = (np.abs(alone - together) / _state_ranges(plant)).max()
        if not worst <= PREDICT_RTOL:
            raise CheckFailed(
                f"predict on {N_POINTS} points at once and one at a time differ by {worst:.3g} of the state "
                f"ranges (tolerance {PREDICT_RTOL:g})"
            )
        return f"largest difference {worst:.2g} of the state ranges"

    def described(plant_name: str):
        surrogate, plant = bound_or_skip(plant_name)
        if not callable(getattr(surrogate, "description", None)):
            raise CheckSkipped("it has no description() (the efe and ece embeddings need one)")
        if "horizon-model" in surrogate.PROVIDES:
            raise CheckSkipped(
                "it predicts the whole horizon: no one-step layers to describe (its rollout is used)"
            )
        _, x, u = _random_points(plant, N_POINTS)
        predicted = surrogate.predict(x, u)
        description = surrogate.description()
        for what, d in (
            ("description()", description),
            ("its dense equivalent", description.dense_equivalent()),
        ):
            worst = (np.abs(d.evaluate(x, u) - predicted) / _state_ranges(plant)).max()
            if not worst <= PREDICT_RTOL:
                raise CheckFailed(
                    f"{what} evaluated at {N_POINTS} random points differs from predict by {worst:.3g} of the "
                    f"state ranges (tolerance {PREDICT_RTOL:g})"
                )
        return f"largest difference {worst:.2g} of the state ranges"

    def binds_somewhere():
        if not any(not isinstance(bound(p), str) for p in plants):
            raise CheckFailed(f"binds to none of the plants {', '.join(plants)}, so nothing else was checked")

    checks = []
    for p in plants:
        checks += [
            Check("surrogate", entry.name, f"binds to {p}", functools.partial(binds, p)),
            Check(
                "surrogate",
                entry.name,
                f"predict on {p} is batched and unbatched consistent",
                functools.partial(batched, p),
            ),
            Check(
                "surrogate",
                entry.name,
                f"description reproduces predict on {p}",
                functools.partial(described, p),
            ),
        ]
    return [*checks, Check("surrogate", entry.name, "binds to at least one plant", binds_somewhere)]


# ---- embeddings, backends, transcribers -----------------------------------------------------------
def _combination_checks(
    registry, entry, plant: str | None = None, surrogate: str | None = None, *, kind: str
) -> list[Check]:
    references = {}  # plant name -> its reference loop and records, run once

    def reference(plant_name: str, options: dict):
        if plant_name not in references:
            loop, records = _closed_loop(
                registry, {"plant": {"name": plant_name, "options": options}}, AGREEMENT_STEPS
            )
            failed = _failed_solves(records)
            if failed:
                raise CheckFailed(f"the reference {_combination_id(loop)} itself failed: {failed}")
            references[plant_name] = loop, records
        return references[plant_name]

    def agrees():
        """The first combination with this component that is available, not the reference and not refused."""
        passed_over = []
        for choice in _available_choices(registry, kind, entry.name, plant, surrogate, passed_over):
            label = "-".join(n for n in choice.values() if n)
            plant_component = registry.get("plant", choice["plant"]).cls()
            options = _horizon(plant_component, AGREEMENT_HORIZON)
            ref_loop, expected = reference(choice["plant"], options)
            resolved = ref_loop.experiment.resolved
            ref_names = {k: resolved[k] and resolved[k]["name"] for k in KINDS}
            if ref_names == choice:
                continue
            config = {
                **{k: n for k, n in choice.items() if n is not None},
                "plant": {"name": choice["plant"], "options": options},
            }
            try:
                _, records = _closed_loop(registry, config, AGREEMENT_STEPS)
            except (
                SurrogateNMPCError
            ) as exc:  # e.g. no trained surrogate for this plant, or a build too large
                passed_over.append(f"{label}: {_one_line(exc)}")
                continue
            failed = _failed_solves(records)
            if failed:
                raise CheckFailed(f"{label}: {failed}")
            methods = [
                registry.get("transcriber", t).cls.PROVIDES
                for t in (choice["transcriber"], ref_names["transcriber"])
            ]
            same_nlp = choice["embedding"] == ref_names["embedding"] and methods[0] == methods[1]
            iterates = registry.get("backend", choice["backend"]).cls.REAL_TIME_ITERATES
            tolerance = SAME_NLP_TOL if same_nlp and not iterates else OTHER_MODEL_TOL
            du, dy = closed_loop_differences(plant_component, records, expected)
            against = f"{label} against {_combination_id(ref_loop)} over {AGREEMENT_STEPS} steps"
            if not max(du, dy) <= tolerance:
                raise CheckFailed(
                    f"{against}: inputs differ by {du:.3g} and outputs by {dy:.3g} of their ranges "
                    f"(tolerance {tolerance:g})"
                )
            return f"{against}: largest difference {max(du, dy):.2g} of the ranges (tolerance {tolerance:g})"
        among = "".join(f" with {k} {n!r}" for k, n in (("plant", plant), ("surrogate", surrogate)) if n)
        raise CheckSkipped(
            f"no combination with {kind} {entry.name!r}{among} runs here: "
            f"{'; '.join(dict.fromkeys(passed_over)) or 'none but the reference'}"
        )

    return [Check(kind, entry.name, "closed loop agrees with the mechanistic reference", agrees)]


def _available_choices(registry, kind: str, name: str, plant, surrogate, passed_over: list):
    """kind -> name of each compatible combination with the component (and `plant`, `surrogate` where given)
    whose parts are all available, in the registry's order of plants, surrogates and embeddings, and
    for each of those the default transcriber first and the default backends first
    (`PREFERRED_BACKENDS`, as a configuration without a backend gets); the reasons of those passed over are appended to `passed_over`."""

    default_transcriber = ExperimentConfig.model_fields["transcriber"].default.name
    combinations = list(compatible_combinations(registry, plant))
    models: dict[tuple, int] = {}  # (plant, surrogate, embedding) -> its place in the registry's order
    for combination in combinations:
        models.setdefault(combination[:3], len(models))

    def preference(combination):
        backend, transcriber = (combination[list(KINDS).index(kind)] for kind in ("backend", "transcriber"))
        rank = PREFERRED_BACKENDS.index(backend) if backend in PREFERRED_BACKENDS else len(PREFERRED_BACKENDS)
        return models[combination[:3]], transcriber != default_transcriber, rank

    for combination in sorted(combinations, key=preference):
        choice = dict(zip(KINDS, combination))
        if choice[kind] != name or (surrogate is not None and choice["surrogate"] != surrogate):
            continue
        missing = [
            f"{k} {n}: {a.reason}"
            for k, n in choice.items()
            if n is not None
            for a in [registry.get(k, n).availability()]
            if not a
        ]
        if missing:
            passed_over.append("; ".join(missing))
        else:
            yield choice


def closed_loop_cost(plant, steps) -> float:
    """A closed loop's summed stage cost: the weighted squared setpoint errors of its outputs and its
    input moves (eq. 34 along the loop, not a horizon), from step records or `steps.jsonl` dicts."""
    weights_y, weights_u = plant.output_weights(), plant.input_move_weights()
    total, previous = 0.0, np.asarray(plant.initial_input(), dtype=float)
    for record in steps:
        get = record.get if isinstance(record, dict) else lambda key, r=record: getattr(r, key)
        total += float(np.sum(weights_y * (np.asarray(get("setpoint")) - np.asarray(get("y"))) ** 2))
        total += float(np.sum(weights_u * (np.asarray(get("u")) - previous) ** 2))
        previous = np.asarray(get("u"), dtype=float)
    return total


def closed_loop_differences(plant, steps, reference) -> tuple[float, float]:
    """The largest difference of two closed loops' inputs and outputs, each relative to its bound range.

    `steps` and `reference` are step records (`StepRecord`s or the dicts of `steps.jsonl`) of equal length."""

    def array(records, key):
        return np.array([r[key] if isinstance(r, dict) else getattr(r, key) for r in records], dtype=float)

    if len(steps) != len(reference):
        raise CheckFailed(f"{len(steps)} steps against {len(reference)} in the reference")
    u_lo, u_hi = plant.input_bounds()
    x_lo, x_hi = plant.state_bounds()
    y_range = np.array([x_hi[f, v] - x_lo[f, v] for f, v in plant.OUTPUT_NODES])
    du = np.abs(array(steps, "u") - array(reference, "u")) / (u_hi - u_lo)
    dy = np.abs(array(steps, "y") - array(reference, "y")) / y_range
    return float(du.max()), float(dy.max())
