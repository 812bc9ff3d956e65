"""Explicit constraint embedding (ECE): the surrogate written as algebraic constraints, with OMLT on
the Pyomo backends and as CasADi MX matrix equations on casadi-ipopt (`ece_casadi`).

One OMLT block per step k models x_{k+1} = NN(x_k, u_k) (paper eq. 3), linked to the transcription's
variables by equalities. Full space (`ece-fs`) gives every pre- and post-activation value its own
variable; reduced space (`ece-rs`) nests the layers as expressions. Conv1d layers are given to OMLT
as the dense layers they are (a no-padding convolution is a banded matrix; `dense_equivalent`), so
the convolution bias is kept (OMLT's own ConvLayer2D drops it) and the PICNN also has a reduced
space form (OMLT's reduced space takes dense layers only). Every activation is written from the
description's `Activation` (OMLT's smooth formulations know only tanh, sigmoid and softplus): reduced
space nests `Activation.pyomo`, full space adds, for relu, leaky_relu and elu, a variable
p = max(ẑ, 0) held by a complementarity (both in `networks.omlt_writer`).

Two things the reference study lacked:
- a formulation check: before the first solve the built formulation is evaluated at random points
  and compared with the torch network, layer by layer, and a mismatch stops the run naming the layer;
- forward-pass initialization: every auxiliary variable gets its value from a forward pass at the
  initial guess and at every warm start, instead of OMLT's zeros.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..errors import ConfigError, FormulationMismatchError, ProblemTooLargeError, UnsupportedNetworkError
from ..interfaces.component import modules_available
from ..interfaces.embedding import Embedding, StepFormulation
from ..memory import available_memory_bytes
from ..networks.omlt_writer import (
    full_space_formulation,
    has_positive_part,
    omlt_network,
    reduced_space_formulation,
)
from .kinks import NetworkEmbedding, NetworkOptions, hessian_option, refuse_gauss_newton_on_stages

#: how far beyond the training box (in scaled units, the box is [-1, 1]) a network input may go:
#: the measured state x_0 can sit slightly outside the state bounds
SCALED_INPUT_BOUND = 1.5


class ECEConfig(NetworkOptions):
    initialize: bool = Field(
        True,
        description="initialize auxiliary variables by a forward pass (false: OMLT's defaults, as in the paper)",
    )
    check_formulation: bool = Field(
        True, description="compare the formulation with the torch network before the first solve"
    )
    check_points: int = Field(3, ge=1)
    check_tolerance: float = Field(1e-8, gt=0)


class ECEFormulation(StepFormulation):
    """What an ECE embedding writes into one NLP: the flat, dense network its OMLT blocks are made of,
    and every block variable's value by a forward pass (in the order of `block_variables`)."""

    def __init__(self, description, full_space: bool, initialize: bool):
        self.description, self.full_space, self.initialize = description, full_space, initialize
        self.net, self.layers, self.input_weights = omlt_network(description, SCALED_INPUT_BOUND)

    def omlt_formulation(self):
        build = full_space_formulation if self.full_space else reduced_space_formulation
        return build(self.net, self.layers, self.input_weights)

    def block_variables(self, block):
        """The block's variables in the order of `values` (inputs, scaled inputs, layers, outputs;
        per layer its pre-activations, activations and, for the relu family, positive parts)."""
        import pyomo.environ as pyo

        entries = [*block.inputs.values(), *block.scaled_inputs.values()]
        for layer in self.net.layers:
            layer_block = block.layer[id(layer)]
            for name in ("zhat", "z", "p"):
                component = layer_block.component(name)
                if isinstance(component, pyo.Var):
                    entries += list(component.values())
        entries += [*block.scaled_outputs.values(), *block.outputs.values()]
        return entries

    def forward(self, x, u):
        """(inputs, scaled inputs, [(pre-activation, activation) per layer]) for batches x, u."""
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        scaled, layers = self.description.layer_values(x, u)
        return np.concatenate([x.reshape(len(x), -1), u], axis=1), scaled, layers

    def values(self, x, u):
        """Every block variable's value, per step (rows) for batches x, u."""
        inputs, scaled, layers = self.forward(x, u)
        parts = [inputs, scaled]
        if self.full_space:
            parts.append(scaled)  # the input layer's z
            for layer, (pre, post) in zip(list(self.net.layers)[1:], layers):
                parts += [pre, post]
                if (
                    has_positive_part(self.layers[id(layer)].activation)
                    and self.layers[id(layer)].norm is None
                ):
                    parts.append(np.maximum(pre, 0.0))
        out = layers[-1][1]
        state_shape = self.description.state_shape
        parts += [
            out,
            self.description.scaling.unscale_x(out.reshape(len(out), *state_shape)).reshape(len(out), -1),
        ]
        return np.concatenate(parts, axis=1)

    def auxiliary_values(self, x, u):
        return {"ece_aux": self.values(x, u)} if self.initialize else {}


def _rows(block, descend_into):
    """What must hold in a Pyomo block at the forward pass: its constraints' bodies and its variables,
    each with its bounds (a missing side infinite), as (expressions, lower, upper)."""
    import pyomo.environ as pyo

    constraints = list(block.component_data_objects(pyo.Constraint, active=True, descend_into=descend_into))
    variables = list(block.component_data_objects(pyo.Var, descend_into=descend_into))
    rows = constraints + variables
    lower = np.array([-np.inf if r.lb is None else r.lb for r in rows])
    upper = np.array([np.inf if r.ub is None else r.ub for r in rows])
    return [c.body for c in constraints] + variables, lower, upper


def _violation(values, lower, upper):
    """How far values lie outside [lower, upper] at most (for an equality: its residual)."""
    return np.maximum(np.maximum(lower - values, values - upper), 0.0).max(initial=0.0)


#: what a backend must provide for ECE: Pyomo models (OMLT blocks) or CasADi matrix equations
ECE_BACKEND_TAGS = ("pyomo", "matrix-equations")


class OMLTEmbedding(NetworkEmbedding, Embedding):
    """Shared by the full- and reduced-space ECE embeddings; `FULL_SPACE` picks the formulation (full space:
    OMLT's with our sparse dense layer; reduced space: ours, see `networks.omlt_writer`). On a builder that takes
    matrix equations (casadi-ipopt) the same formulation is written in CasADi MX (`ece_casadi`)."""

    Config = ECEConfig
    PROVIDES = frozenset({"step-constraints", "explicit-step"})
    REQUIRES = frozenset({"surrogate", "direct-transcription"})
    #: measured with benchmarks/bench_linear_solvers.py (docs/benchmarks.md, "Linear solvers")
    SOLVER_HINTS = {"linear_solver": "mumps", "mumps_ordering": "auto"}
    FULL_SPACE: bool

    config: ECEConfig

    @classmethod
    def available(cls):
        return modules_available("omlt", "torch", hint="pip install 'surrogate-nmpc[omlt]'")

    @classmethod
    def refusal(cls, classes):
        backend = classes.get("backend")
        if backend is None or any(tag in backend.PROVIDES for tag in ECE_BACKEND_TAGS):
            return None
        return (
            f"embedding {cls.NAME!r} needs a backend that provides {' or '.join(ECE_BACKEND_TAGS)} "
            f"(OMLT blocks or CasADi MX), which backend {backend.NAME!r} does not"
        )

    def gauss_newton(self) -> bool:
        """Whether the network's second derivatives are left out of the Lagrangian's Hessian."""
        return False

    def add_step_model(self, builder, plant, surrogate, x_next, x, u):
        description = self.network(surrogate).dense_equivalent()
        if "matrix-equations" in builder.PROVIDES:
            return self.add_matrix_step_model(builder, plant, surrogate, description, x_next, x, u)
        if self.gauss_newton():
            raise ConfigError(
                f"{self.NAME}'s hessian = 'gauss-newton' on a Pyomo backend: Pyomo hands Ipopt the exact "
                "Hessian of every expression; use casadi-ipopt, or efe with hessian = 'gauss-newton'"
            )
        import pyomo.environ as pyo
        from omlt import OmltBlock

        for index, layer in enumerate(description.layers):
            if layer.activation is not None and not layer.activation.in_pyomo:
                raise UnsupportedNetworkError(
                    f"{self.NAME} on a Pyomo backend: layer {index + 1} uses {layer.activation}, which has no Pyomo "
                    "expression (Pyomo has no erf); use casadi-ipopt, efe, or GELU(approximate='tanh')"
                )
        self.refuse_if_too_large(description, surrogate, len(x))
        formulation = ECEFormulation(description, self.FULL_SPACE, self.config.initialize)
        if self.config.check_formulation:
            self.check(plant, surrogate, formulation)
        m, steps = builder.model, len(x)
        m.ece = OmltBlock(range(steps))
        aux = []
        for k in range(steps):
            m.ece[k].build_formulation(formulation.omlt_formulation())
            aux.append(formulation.block_variables(m.ece[k]))
        r = np.concatenate([x.reshape(steps, -1), u], axis=1)
        out = x_next.reshape(steps, -1)
        m.ece_inputs = pyo.Constraint(
            range(steps), range(r.shape[1]), rule=lambda m, k, i: m.ece[k].inputs[i] == r[k, i]
        )
        m.ece_outputs = pyo.Constraint(
            range(steps), range(out.shape[1]), rule=lambda m, k, i: m.ece[k].outputs[i] == out[k, i]
        )
        builder.register_variable("ece_aux", np.array(aux, dtype=object))
        return formulation

    def add_matrix_step_model(self, builder, plant, surrogate, description, x_next, x, u):
        """The formulation as CasADi MX matrix equations (`ece_casadi`), checked before it is added."""
        from .ece_casadi import CasadiECEFormulation

        if self.gauss_newton():
            refuse_gauss_newton_on_stages(self.NAME, builder)

        formulation = CasadiECEFormulation(
            description, self.FULL_SPACE, self.config.initialize, self.NAME, SCALED_INPUT_BOUND
        )
        if self.config.check_formulation:
            self.check_matrix(plant, surrogate, formulation)
        formulation.add(builder, x_next, x, u, gauss_newton=self.gauss_newton())
        return formulation

    def predict_step(self, plant, surrogate, x, u):
        return surrogate.predict(x, u)

    def refuse_if_too_large(self, description, surrogate, steps):
        """Full space has no size limit of its own (its rows are one neuron each)."""

    # ---- the formulation check ------------------------------------------------------------
    def check_points(self, plant, surrogate, description, seed: int = 0):
        """Random states and inputs inside the training box, and the torch network's x_{k+1} there, once
        the numpy description is found to reproduce the torch network at them."""
        s = description.scaling
        rng = np.random.default_rng(seed)
        n = self.config.check_points
        x = rng.uniform(s.x_lo, s.x_hi, (n, *plant.state_shape))
        u = rng.uniform(s.u_lo, s.u_hi, (n, plant.n_inputs))
        self._raise_if(
            np.abs(self.exact_network(surrogate).evaluate(x, u) - surrogate.predict(x, u)).max(),
            self.config.check_tolerance,
            "the network description (numpy layers) against the torch network",
        )
        return x, u, description.evaluate(x, u)  # the network written: smoothed where it was

    def check_matrix(self, plant, surrogate, formulation):
        """The check of the CasADi MX formulation (`ece_casadi`): its residuals (full space) or values
        (reduced space) at the forward pass of random inputs inside the training box, layer by layer."""
        x, u, reference = self.check_points(plant, surrogate, formulation.description)
        gaps = formulation.layer_gaps(x, u, reference)
        for index, (gap, layer) in enumerate(zip(gaps, formulation.network.layers)):
            n_out, n_in = layer.weight.shape
            skip = "" if layer.input_weight is None else f" + {layer.input_weight.shape[1]} from the input"
            self._raise_if(
                gap,
                self.config.check_tolerance,
                f"layer {index + 1} of {len(gaps)} ({n_in}{skip} -> {n_out}, {layer.activation or 'linear'})",
            )

    def check(self, plant, surrogate, formulation: ECEFormulation):
        """Evaluate a scratch copy of the formulation at random inputs inside the training box and
        compare it with the torch network, layer by layer."""
        import pyomo.environ as pyo
        from omlt import OmltBlock

        from ..backends.pyomo_to_casadi import numeric_function

        x, u, _ = self.check_points(plant, surrogate, formulation.description)
        n, tol = len(x), self.config.check_tolerance
        m = pyo.ConcreteModel()
        m.block = OmltBlock()
        m.block.build_formulation(formulation.omlt_formulation())
        variables = formulation.block_variables(m.block)
        layers = list(formulation.net.layers)[1:]
        # what is evaluated: the block's own rows (scaling, assignments, bounds), then per layer either
        # its rows (full space: each holds when the layer matches: the equalities to zero, the
        # complementarity's inequalities and the variables' bounds at the forward pass) or its outputs,
        # which must equal the forward pass's (reduced space)
        groups = [_rows(m.block, descend_into=False)]
        for layer in layers:
            block = m.block.layer[id(layer)]
            groups.append(
                _rows(block, descend_into=True) if self.FULL_SPACE else (list(block.z.values()), None, None)
            )
        evaluate = numeric_function(variables, [e for g, _, _ in groups for e in g], "formulation check")
        bounds = np.cumsum([0] + [len(g) for g, _, _ in groups])
        for i in range(n):
            values = evaluate(formulation.values(x[i : i + 1], u[i : i + 1])[0])
            forward = formulation.forward(x[i : i + 1], u[i : i + 1])[2]
            for index, (layer, (_, post)) in enumerate(zip(layers, forward)):
                _, lower, upper = groups[index + 1]
                got = values[bounds[index + 1] : bounds[index + 2]]
                activation = formulation.layers[id(layer)].activation or "linear"
                skip = formulation.input_weights.get(id(layer))
                sizes = f"{layer.input_size[0]}" + (
                    "" if skip is None else f" + {skip.shape[1]} from the input"
                )
                self._raise_if(
                    _violation(got, post[0], post[0]) if lower is None else _violation(got, lower, upper),
                    tol,
                    f"layer {index + 1} of {len(layers)} ({sizes} -> {layer.output_size[0]}, {activation})",
                )
            self._raise_if(
                _violation(values[: bounds[1]], *groups[0][1:]),
                tol,
                "the input/output scaling, assignment and bounds",
            )

    def _raise_if(self, gap, tol, where):
        if not gap <= tol:
            raise FormulationMismatchError(
                f"formulation check of {self.NAME}: {where} differs from the torch network by {gap:.3g} "
                f"(tolerance {tol:g}) at a random input inside the training box"
            )


class ECEFullSpace(OMLTEmbedding):
    NAME = "ece-fs"
    DESCRIPTION = (
        "the surrogate as OMLT full-space constraints (a variable for every neuron), one block per step"
    )
    FULL_SPACE = True


#: memory of an ece-rs build per term of its symbolic Hessian: above the 304 and 345 bytes each further
#: term cost on the PICNNs of Benchmarks 2 and 1, and the 373 and 394 of their whole builds at P = 10
#: and 40 (docs/benchmarks.md, "ECE-RS build size")
BYTES_PER_HESSIAN_TERM = 400
#: the share of the available memory the default limit lets the Hessian take (the model, the
#: translation and the solver need the rest)
HESSIAN_MEMORY_SHARE = 0.8
#: the memory assumed where the platform tells none
ASSUMED_MEMORY_BYTES = 16 * 2**30


class ECEReducedSpaceConfig(ECEConfig):
    max_hessian_terms: float | None = Field(
        None,
        gt=0,
        description="refuse to build when the estimated symbolic Hessian of the nested rows is larger; "
        f"default: what fits in {HESSIAN_MEMORY_SHARE:.0%} of the memory available at build time at "
        f"{BYTES_PER_HESSIAN_TERM} bytes per term (docs/benchmarks.md, 'ECE-RS build size')",
    )
    hessian: Literal["exact", "gauss-newton"] = hessian_option()


class ECEReducedSpace(OMLTEmbedding):
    NAME = "ece-rs"
    DESCRIPTION = (
        "the surrogate as OMLT reduced-space expressions (no auxiliary neuron variables), one block per step"
    )
    FULL_SPACE = False
    Config = ECEReducedSpaceConfig

    config: ECEReducedSpaceConfig

    def gauss_newton(self):
        return self.config.hessian == "gauss-newton"

    def refuse_if_too_large(self, description, surrogate, steps):
        """Stop before building what cannot fit in memory.

        Every output of a step is one nested expression over all its inputs, so the exact Hessian the
        backend derives symbolically costs about one sweep of the step's expression graph (one term per
        nonzero weight) per input direction: steps x weights x inputs terms. Memory and build time grow
        with it (docs/benchmarks.md, "ECE-RS build size", has the measured bytes per term)."""
        weights = sum(
            int(np.count_nonzero(layer.weight))
            + (0 if layer.input_weight is None else int(np.count_nonzero(layer.input_weight)))
            for layer in description.layers
        )
        inputs = description.layers[0].weight.shape[1]
        terms = steps * weights * inputs
        limit, why = self.hessian_term_limit()
        if terms > limit:
            raise ProblemTooLargeError(
                f"{self.NAME} with surrogate {surrogate.NAME!r}: {steps} steps of {weights:,} nonzero weights over "
                f"{inputs} inputs make a symbolic Hessian of about {terms:.2g} terms, "
                f"{terms * BYTES_PER_HESSIAN_TERM / 2**30:,.1f} GiB at {BYTES_PER_HESSIAN_TERM} bytes each "
                f"(limit {limit:.2g} terms: {why}). "
                "Use ece-fs (a variable per neuron keeps every row small) or efe for this network, or raise the limit."
            )

    def hessian_term_limit(self) -> tuple[float, str]:
        """The largest estimate built, and what it stands for: `max_hessian_terms` where set, else what
        fits in HESSIAN_MEMORY_SHARE of the memory available now."""
        if self.config.max_hessian_terms is not None:
            return self.config.max_hessian_terms, "max_hessian_terms"
        available = available_memory_bytes()
        if available is None:  # the platform does not say: assume a 16 GiB machine
            available = ASSUMED_MEMORY_BYTES
            return (
                HESSIAN_MEMORY_SHARE * available / BYTES_PER_HESSIAN_TERM,
                f"{HESSIAN_MEMORY_SHARE:.0%} of an assumed 16 GiB (the available memory is unknown here); "
                "set max_hessian_terms to change it",
            )
        return (
            HESSIAN_MEMORY_SHARE * available / BYTES_PER_HESSIAN_TERM,
            f"{HESSIAN_MEMORY_SHARE:.0%} of the {available / 2**30:.1f} GiB available; set max_hessian_terms to change it",
        )
