"""External function evaluation (EFE): the surrogate enters the NLP as equations evaluated in torch.

The horizon's equations w_k = x_{k+1} - F(x_k, u_k) = 0, k = 0..P-1 (paper eq. 16), over
y = (x_0..x_P, u_0..u_{M-1}), are handed to the backend as `ExternalEquations`: a PyNumero grey
box on Pyomo backends, CasADi callbacks on casadi-ipopt. `derivatives = "structured"` evaluates all
steps in one batched torch call and fills the block-sparse Jacobian and the block-diagonal Hessian
from per-step blocks, computed layer by layer (`networks.torch_eval`); `"dense"` differentiates the whole residual vector over all of y, as the
reference study did, and gives the same numbers slower. `device` says where the torch side runs
(a GPU with `cuda`); Ipopt always receives float64 numpy arrays.

`evaluator = "casadi"` evaluates the network in CasADi instead (`networks.casadi_eval`: every layer a
matrix operation over all steps), for networks small enough that torch's per-call overhead
dominates: on casadi-ipopt the equations are MX expressions of the NLP (derivatives by CasADi's AD,
matrix products), on the Pyomo backends the grey box calls compiled CasADi Functions of them.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..interfaces.backend import ExternalEquations
from ..interfaces.embedding import Embedding
from .kinks import NetworkEmbedding, NetworkOptions, hessian_option, refuse_gauss_newton_on_stages


class EFEConfig(NetworkOptions):
    derivatives: Literal["structured", "dense"] = Field(
        "structured",
        description="structured: batched per-step blocks; dense: the paper's full jacrev/hessian",
    )
    device: str = Field(
        "cpu",
        description="torch device of the derivative evaluation (cpu, cuda, cuda:N); results return as float64",
    )
    evaluator: Literal["torch", "casadi"] = Field(
        "torch",
        description="torch: the network and its derivatives in torch; casadi: as CasADi MX matrix "
        "expressions (on casadi-ipopt part of the NLP, elsewhere compiled Functions behind the grey box)",
    )

    hessian: Literal["exact", "gauss-newton"] = hessian_option()

    @model_validator(mode="after")
    def _derivatives_are_torch(self):
        if self.evaluator == "casadi" and self.derivatives == "dense":
            raise ValueError(
                "derivatives = 'dense' is a torch evaluator option; evaluator 'casadi' takes none"
            )
        return self


class HorizonEquations(ExternalEquations):
    """x_{k+1} - F(x_k, u_{min(k, M-1)}) for k < P, over y = (x_0..x_P flat, u_0..u_{M-1} flat).

    Ipopt asks for the values, the Jacobian and the Hessian at one point, and for the values again
    within its derivative calls: the structured path does one forward pass per point, which gives
    the values and the Jacobian and keeps what the Hessian needs, and caches them under the exact
    bytes of y (the Hessian also under the multipliers' bytes). Returned arrays are read-only."""

    def __init__(self, derivatives, horizon: int, moves: int, dense: bool = False):
        import torch

        self.torch, self.d, self.dense = torch, derivatives, dense
        P, M, nx, nu = horizon, moves, derivatives.n_x, derivatives.n_u
        self.P, self.M, self.nx, self.nu = P, M, nx, nu
        self.n_inputs, self.n_equations = (P + 1) * nx + M * nu, P * nx
        steps = np.arange(P)
        x_cols = steps[:, None] * nx + np.arange(nx)  # (P, nx): columns of x_k
        u_cols = (P + 1) * nx + np.minimum(steps, M - 1)[:, None] * nu + np.arange(nu)
        self.z_cols = np.concatenate([x_cols, u_cols], axis=1)  # (P, nz): columns of z_k = (x_k, u_k)
        self.next_cols = x_cols + nx  # (P, nx): columns of x_{k+1}
        rows = steps[:, None] * nx + np.arange(nx)  # (P, nx)
        nz = nx + nu
        # Jacobian: +I on x_{k+1}, then -dF/dz_k as a dense (nx, nz) block per step
        self._jac = (
            np.concatenate([rows.ravel(), np.repeat(rows.ravel(), nz)]),
            np.concatenate(
                [self.next_cols.ravel(), np.tile(self.z_cols, (1, nx)).reshape(P, nx, nz).ravel()]
            ),
        )
        # Hessian: lower triangles of the per-step (nz, nz) blocks; u_{M-1} is shared by the held steps,
        # so blocks overlap there and are summed into one pattern
        ii, jj = np.tril_indices(nz)
        r = np.maximum(self.z_cols[:, ii], self.z_cols[:, jj]).ravel()
        c = np.minimum(self.z_cols[:, ii], self.z_cols[:, jj]).ravel()
        keys, hess_slot = np.unique(r * self.n_inputs + c, return_inverse=True)
        self._hess = (keys // self.n_inputs, keys % self.n_inputs)
        device = derivatives.device
        self._tril = torch.as_tensor(ii * nz + jj, device=device)
        self._hess_slot = torch.as_tensor(hess_slot.ravel(), device=device)
        self._point = self._hessian = (None, None)  # (key, cached results)

    def _evaluate(self, y):
        """(residuals, Jacobian values, forward pass) at y, computed once per point."""
        y = np.ascontiguousarray(y, dtype=float)
        key = y.tobytes()
        if self._point[0] != key:
            d = self.d
            forward = d.forward(d.tensor(y[self.z_cols]))
            residuals = (y[self.next_cols] - forward.values.cpu().numpy()).ravel()
            jacobian = np.empty(len(self._jac[0]))
            jacobian[: self.n_equations] = 1.0
            jacobian[self.n_equations :] = (-d.jacobians(forward)).reshape(-1).cpu().numpy()
            residuals.flags.writeable = jacobian.flags.writeable = False
            self._point = (key, (residuals, jacobian, forward))
        return self._point[1]

    def _residual_torch(self, y):
        """The whole residual vector as one torch function of y (for the dense reference)."""
        torch = self.torch
        x = y[: (self.P + 1) * self.nx].reshape(self.P + 1, *self.d.state_shape)
        moves = y[(self.P + 1) * self.nx :].reshape(self.M, self.nu)
        u = moves[torch.as_tensor(np.minimum(np.arange(self.P), self.M - 1), device=y.device)]
        return (x[1:] - self.d.network(x[:-1], u)).reshape(-1)

    def residuals(self, y):
        if not self.d.structured:  # no layer-by-layer forward pass: the horizon's torch function
            with self.torch.no_grad():
                return self._residual_torch(self.d.tensor(y)).cpu().numpy()
        return self._evaluate(y)[0]

    def jacobian_structure(self):
        return self._jac

    def jacobian(self, y):
        if self.dense:
            full = self.d.dense_jacobian(self._residual_torch, y)
            return full[self._jac]
        return self._evaluate(y)[1]

    def hessian_structure(self):
        return self._hess

    def hessian(self, y, multipliers):
        if self.dense:
            return self.d.dense_hessian(self._residual_torch, y, multipliers)[self._hess]
        multipliers = np.ascontiguousarray(multipliers, dtype=float)
        forward = self._evaluate(y)[2]
        key = (self._point[0], multipliers.tobytes())
        if self._hessian[0] != key:
            d = self.d
            blocks = d.hessians(forward, d.tensor(multipliers.reshape(self.P, self.nx)))
            lower = -blocks.reshape(self.P, -1)[:, self._tril].reshape(-1)  # the residual is x_{k+1} - F
            summed = lower.new_zeros(len(self._hess[0])).index_add_(0, self._hess_slot, lower)
            values = summed.cpu().numpy()
            values.flags.writeable = False
            self._hessian = (key, values)
        return self._hessian[1]


class FirstOrderEquations(ExternalEquations):
    """Equations whose second derivatives the NLP leaves out (a Gauss–Newton Hessian): the values and
    the Jacobian of `equations`, an empty Hessian."""

    def __init__(self, equations: ExternalEquations):
        self.equations = equations
        self.n_inputs, self.n_equations = equations.n_inputs, equations.n_equations

    def residuals(self, y):
        return self.equations.residuals(y)

    def jacobian_structure(self):
        return self.equations.jacobian_structure()

    def jacobian(self, y):
        return self.equations.jacobian(y)

    def hessian_structure(self):
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)

    def hessian(self, y, multipliers):
        return np.zeros(0)


class NetworkEquations(ExternalEquations):
    """x_{k+1} - F(x_k, u_{min(k, M-1)}) for k < P over y = (x_0..x_P flat, u_0..u_{M-1} flat), the
    layout of EFE's `HorizonEquations`, as compiled CasADi Functions of the MX network: values,
    the Jacobian and the lower triangle of the Hessian of multipliers . residuals, by CasADi's AD."""

    def __init__(self, network, horizon: int, moves: int):
        ca = network.ca
        P, M, nx, nu = horizon, moves, network.n_x, network.n_u
        self.n_inputs, self.n_equations = (P + 1) * nx + M * nu, P * nx
        y, lam = ca.MX.sym("y", self.n_inputs), ca.MX.sym("lam", self.n_equations)
        x = ca.reshape(y[: (P + 1) * nx], nx, P + 1)
        u = ca.reshape(y[(P + 1) * nx :], nu, M)[:, [min(k, M - 1) for k in range(P)]]
        r = ca.vec(x[:, 1:] - network.step(x[:, :-1], u))
        jacobian = ca.jacobian(r, y)
        hessian = ca.tril(ca.hessian(ca.dot(lam, r), y)[0])
        self._values = ca.Function("efe_values", [y], [r])
        self._jacobian = ca.Function("efe_jacobian", [y], [jacobian])
        self._hessian = ca.Function("efe_hessian", [y, lam], [hessian])
        self._jac = tuple(np.asarray(i, dtype=int) for i in jacobian.sparsity().get_triplet())
        self._hess = tuple(np.asarray(i, dtype=int) for i in hessian.sparsity().get_triplet())

    def residuals(self, y):
        return np.asarray(self._values(y)).ravel()

    def jacobian_structure(self):
        return self._jac

    def jacobian(self, y):
        return np.asarray(self._jacobian(y).nonzeros())

    def hessian_structure(self):
        return self._hess

    def hessian(self, y, multipliers):
        return np.asarray(self._hessian(y, multipliers).nonzeros())


def _unique_rows(rows):
    """The distinct rows of an object array whose repeated rows are the same objects (held inputs)."""
    out = [rows[0]]
    for row in rows[1:]:
        if row[0] is not out[-1][0]:
            out.append(row)
    return np.stack(out)


class EFEEmbedding(NetworkEmbedding, Embedding):
    NAME = "efe"
    DESCRIPTION = (
        "the surrogate as external equations: values, Jacobian and Hessian from batched torch derivatives"
    )
    Config = EFEConfig
    PROVIDES = frozenset({"step-constraints", "rollout-model", "explicit-step"})
    #: measured with benchmarks/bench_linear_solvers.py (docs/benchmarks.md, "Linear solvers")
    #: (Benchmark 3: QAMD, or AMD, halves the first solve against auto, which picks AMF there)
    SOLVER_HINTS = {"linear_solver": "mumps", "mumps_ordering": "qamd"}
    REQUIRES = frozenset({"surrogate"})
    REQUIRES_WITH = {"direct-transcription": frozenset({"external-functions"})}

    config: EFEConfig

    def derivatives(self, plant, surrogate):
        from ..networks.torch_eval import StepDerivatives
        from ..surrogates.device import torch_device

        return StepDerivatives(self.network(surrogate), torch_device(self.config.device))

    def add_step_model(self, builder, plant, surrogate, x_next, x, u):
        moves = _unique_rows(u)
        gauss_newton = self.config.hessian == "gauss-newton"
        if gauss_newton:
            refuse_gauss_newton_on_stages(self.NAME, builder)
        if self.config.evaluator == "casadi":
            from ..networks.casadi_eval import MXNetwork

            network = MXNetwork(self.network(surrogate))
            # CasADi differentiates MX equations twice itself: without their curvature they go behind callbacks
            if "matrix-equations" in builder.PROVIDES and not gauss_newton:
                steps = len(x)
                builder.add_matrix_equations(
                    "efe",
                    lambda xs, us, xn: xn - network.step(xs, us),
                    x.reshape(steps, -1).T,
                    u.T,
                    x_next.reshape(steps, -1).T,
                )
                return
            equations = NetworkEquations(network, len(x), len(moves))
        else:
            d = self.derivatives(plant, surrogate)
            if not d.structured:  # a layer normalization: torch.func over the horizon, the same numbers
                self._record["derivatives"] = "dense (the network has a layer normalization)"
            equations = HorizonEquations(
                d, len(x), len(moves), self.config.derivatives == "dense" or not d.structured
            )
        if gauss_newton:
            equations = FirstOrderEquations(equations)
        inputs = np.concatenate([x[:1].ravel(), x_next.ravel(), moves.ravel()])
        builder.add_external_equations("efe", equations, inputs)

    def predict_step(self, plant, surrogate, x, u):
        return surrogate.predict(x, u)

    def rollout_model(self, plant, surrogate):
        from ..networks.torch_eval import DenseNetwork
        from .surrogate_rollout import SurrogateRollout

        if "horizon-model" in surrogate.PROVIDES:  # the whole horizon from one call of its own network
            from .horizon_rollout import HorizonRollout

            return HorizonRollout(surrogate.network)

        description = self.network(surrogate)
        return SurrogateRollout(
            DenseNetwork(description.dense_equivalent()),
            plant.state_shape,
            self.derivatives(plant, surrogate),
        )
