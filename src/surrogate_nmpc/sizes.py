"""The size of the NLP a combination would build, estimated before anything is built, and the refusal
of a build that would not fit in memory.

The estimate comes from the plant's sizes (states, inputs, fields, nodes), its horizons and the
surrogate's layer description alone: variables, constraints, Jacobian and Hessian nonzeros, and the
bytes a build of that size takes. It is an upper-ish bound, not a prediction: the counts are exact for
the variables and constraints of the direct transcriptions with the mechanistic and efe embeddings,
and bounds elsewhere (every weight counted as a nonzero, a 3-node stencil per physics row).

`refuse_if_too_large` compares the bytes with the memory this process may have (`memory`) and
refuses, in one line with the estimate, the limit and what to lower, a build that would not fit:
it runs before `Transcriber.build`, so a horizon far too long for the machine is refused in
milliseconds instead of growing until the kernel's out-of-memory killer ends the process. A
third-party embedding or transcriber has no estimate here and is built unchecked.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import ProblemTooLargeError
from .memory import available_memory_bytes

# Bytes of a build per variable or constraint (Pyomo's component objects and their CasADi translation)
# and per Jacobian or Hessian nonzero, on a base: fitted to the peak memory of real builds
# (docs/benchmarks.md, "Build memory", has the measurements), rounded up. SAFETY_FACTOR covers the
# solver's factorization and the rates' spread. Every backend is charged Pyomo's rates (CasADi's own
# builds take less, never more).
BYTES_PER_ROW = 1500
BYTES_PER_NONZERO = 300
BASE_BYTES = 100 * 2**20
SAFETY_FACTOR = 2
#: nodes a physics row reaches: its own and one on each side (upwind differences reach one)
STENCIL_NODES = 3


@dataclass(frozen=True)
class ProblemSize:
    """The estimated size of one NLP and the bytes its build takes."""

    variables: int
    constraints: int
    jacobian_nonzeros: int
    hessian_nonzeros: int

    @property
    def bytes(self) -> int:
        """The bytes a build and solve of this size may take: the calibrated rates (above) with the
        safety factor."""
        rows = self.variables + self.constraints
        nonzeros = self.jacobian_nonzeros + self.hessian_nonzeros
        return SAFETY_FACTOR * (BASE_BYTES + BYTES_PER_ROW * rows + BYTES_PER_NONZERO * nonzeros)

    def describe(self) -> str:
        return (
            f"{self.variables:,} variables, {self.constraints:,} constraints, {self.jacobian_nonzeros:,} Jacobian "
            f"and {self.hessian_nonzeros:,} Hessian nonzeros, about {self.bytes / 2**30:,.1f} GiB"
        )


@dataclass(frozen=True)
class StepSize:
    """What an embedding adds per prediction step beyond the states: auxiliary variables, the rows
    (constraints) of the step model, and their Jacobian and Hessian nonzeros."""

    auxiliary: int
    rows: int
    jacobian_nonzeros: int
    hessian_nonzeros: int


def layer_sizes(description) -> list[tuple[int, int, bool]]:
    """(outputs, nonzero weights at most, nonlinear) of each layer of a network description as
    the dense layers of `dense_equivalent`, counted from the shapes alone (a conv layer's banded
    matrix is not built)."""
    n_fields, length = description.state_shape
    n_inputs = description.n_inputs
    sizes = []
    for index, layer in enumerate(description.layers):
        skip = 0 if layer.input_weight is None else layer.input_weight.size
        if layer.kind == "conv1d":
            out_channels, in_channels, kernel = layer.weight.shape
            out_length = length - kernel + 1
            # the first layer's input channels are repeated over the nodes: one column each
            per_row = n_fields * kernel + n_inputs if index == 0 else in_channels * kernel
            rows = out_channels * out_length
            sizes.append((rows, rows * per_row + skip, layer.activation is not None))
            length = out_length
        else:
            sizes.append((layer.weight.shape[0], layer.weight.size + skip, layer.activation is not None))
    return sizes


def mechanistic_step(plant) -> StepSize:
    """The plant's step residual: one row per state, reaching every field at STENCIL_NODES nodes of the
    next state, the same of the current one, and every input; its second derivatives couple, per
    node, the node's fields in both states and the inputs (the nonlinear terms are local: kinetics,
    flow times a difference)."""
    n_x, (n_fields, n_nodes) = plant.n_states, plant.state_shape
    support, local = 2 * n_fields * STENCIL_NODES + plant.n_inputs, 2 * n_fields + plant.n_inputs
    return StepSize(0, n_x, n_x * support, n_nodes * local * (local + 1) // 2)


def surrogate_step(embedding: str, plant, description) -> StepSize:
    """One step of the network as the embedding writes it: external equations (efe), a variable per
    neuron (ece-fs: OMLT's blocks, which also keep the inputs, scaled inputs and outputs), or nested
    expressions (ece-rs)."""
    n_x, n_u = plant.n_states, plant.n_inputs
    n_in = n_x + n_u
    layers = layer_sizes(description)
    weights = sum(nnz for _, nnz, _ in layers)
    if embedding == "efe":  # x_{k+1} - NN(x_k, u_k): each row dense in the step's inputs
        return StepSize(0, n_x, n_x * (n_in + 1), n_in * (n_in + 1) // 2)
    if embedding == "ece-fs":
        neurons = sum(rows for rows, _, _ in layers)
        nonlinear = sum(rows for rows, _, act in layers if act)
        # inputs, scaled inputs, the input layer's values, per layer its pre-activations, activations and
        # (relu family) positive parts, scaled outputs and outputs
        auxiliary = 3 * n_in + 3 * neurons + 2 * n_x
        rows = 3 * n_in + 3 * neurons + 3 * n_x  # the same, and the links to the states and inputs
        return StepSize(auxiliary, rows, 2 * auxiliary + weights + 2 * neurons, nonlinear)
    if embedding == "ece-rs":  # the outputs nested over the inputs (the symbolic Hessian of the
        # Pyomo form has its own guard, `ECEReducedSpace.refuse_if_too_large`, and its own option)
        return StepSize(
            2 * n_in + 2 * n_x,
            3 * n_in + 3 * n_x,
            n_x * n_in + 4 * (n_in + n_x) + weights,
            n_in * (n_in + 1) // 2,
        )
    raise ValueError(embedding)


def estimate(plant, embedding: str, transcriber: str, description=None, options=None) -> ProblemSize | None:
    """The size of the NLP of a built-in embedding (by name) and transcriber (by name, `options` its
    config) for `plant` and, where the embedding uses one, the surrogate's `description`; None for a
    component this module does not know."""
    cfg = plant.config
    P, M = cfg.prediction_horizon, cfg.control_horizon
    n_x, n_u = plant.n_states, plant.n_inputs
    if transcriber in ("shooting", "condensed") and embedding in ("mechanistic", "efe"):
        # the M moves; state bounds as rows (condensed: one ranged row a state); dense d x / d u
        variables, rows = M * n_u, (2 if transcriber == "shooting" else 1) * P * n_x
        return ProblemSize(
            variables,
            rows,
            rows * variables + P * n_x * P * n_u,
            variables * (variables + 1) // 2,
        )
    if embedding == "mechanistic":
        step = mechanistic_step(plant)
    elif embedding in ("efe", "ece-fs", "ece-rs") and description is not None:
        step = surrogate_step(embedding, plant, description)
    else:
        return None
    if transcriber not in ("direct", "direct-dae"):
        return None
    variables = (P + 1) * n_x + M * n_u + P * step.auxiliary
    constraints = n_x + P * step.rows
    jacobian = n_x + P * step.jacobian_nonzeros
    # the objective: the outputs' squares at every step and the input moves (each couples two moves)
    hessian = P * step.hessian_nonzeros + (P + 1) * plant.n_outputs + 2 * M * n_u
    if transcriber == "direct-dae" and not (options or {}).get("eliminate_derivatives", True):
        # pyomo.dae's derivative variables (d/dt, d/dz) and their discretization equations, 3 nonzeros each
        extra = 2 * (P + 1) * n_x
        variables, constraints, jacobian = variables + extra, constraints + extra, jacobian + 3 * extra
    return ProblemSize(variables, constraints, jacobian, hessian)


def experiment_estimate(experiment) -> ProblemSize | None:
    """`estimate` for an assembled experiment (`assembly.Experiment`); None also for a surrogate that
    gives no layer description (`description()`, which the built-in one-step network surrogates
    have) where the transcription needs one."""
    describe = getattr(experiment.surrogate, "description", None)  # a plugin's surrogate may have none
    rollout = experiment.transcriber.NAME in ("shooting", "condensed")  # its size needs no step model
    description = None
    if describe is not None and experiment.embedding.NAME != "mechanistic" and not rollout:
        description = describe()
    return estimate(
        experiment.plant,
        experiment.embedding.NAME,
        experiment.transcriber.NAME,
        description,
        experiment.transcriber.config.model_dump(),
    )


def refuse_if_too_large(experiment) -> ProblemSize | None:
    """Raise ProblemTooLargeError, in one line with the estimate, the limit and what to lower, when the
    experiment's NLP would take more than the memory available (`memory.available_memory_bytes`;
    where the platform does not say, nothing is refused). Returns the estimate (None where there is
    none)."""
    size = experiment_estimate(experiment)
    if size is None:
        return None
    available = available_memory_bytes()
    if available is None or size.bytes <= available:
        return size
    cfg = experiment.plant.config
    raise ProblemTooLargeError(
        f"the NLP of {experiment.embedding.NAME} with {experiment.transcriber.NAME} would be too large: "
        f"{size.describe()} (estimated), more than the {available / 2**30:,.1f} GiB available; "
        f"lower plant.options.prediction_horizon (now {cfg.prediction_horizon}) or control_horizon "
        f"({cfg.control_horizon}), use a smaller grid or network, or a machine with more memory"
    )
