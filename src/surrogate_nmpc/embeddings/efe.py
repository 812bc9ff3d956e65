"""External function evaluation (EFE): the surrogate enters the NLP as equations evaluated in torch.

The horizon's equations w_k = x_{k+1} - F(x_k, u_k) = 0, k = 0..P-1 (paper eq. 16), over
y = (x_0..x_P, u_0..u_{M-1}), are handed to the backend as `ExternalEquations`: a PyNumero grey
box on Pyomo backends, CasADi callbacks on casadi-ipopt. `derivatives = "structured"` evaluates all
steps in one batched torch call and fills the block-sparse Jacobian and the block-diagonal Hessian
from per-step blocks, computed layer by layer (`surrogate_derivatives`); `"dense"` differentiates the whole residual vector over all of y, as the
reference study did, and gives the same numbers slower.

`evaluator = "casadi"` evaluates the network in CasADi instead (`casadi_network`: every layer a
matrix operation over all steps), for networks small enough that torch's per-call overhead
dominates: on casadi-ipopt the equations are MX expressions of the NLP (derivatives by CasADi's AD,
matrix products), on the Pyomo backends the grey box calls compiled CasADi Functions of them.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..interfaces.backend import ExternalEquations
from ..interfaces.component import ComponentConfig
from ..interfaces.embedding import Embedding


class EFEConfig(ComponentConfig):
    derivatives: Literal["structured", "dense"] = Field(
        "structured",
        description="structured: batched per-step blocks; dense: the paper's full jacrev/hessian",
    )
    evaluator: Literal["torch", "casadi"] = Field(
        "torch",
        description="torch: the network and its derivatives in torch; casadi: as CasADi MX matrix "
        "expressions (on casadi-ipopt part of the NLP, elsewhere compiled Functions behind the grey box)",
    )

    @model_validator(mode="after")
    def _derivatives_are_torch(self):
        if self.evaluator == "casadi" and self.derivatives == "dense":
            raise ValueError(
                "derivatives = 'dense' is a torch evaluator option; evaluator 'casadi' takes none"
            )
        return self


class HorizonEquations(ExternalEquations):
    """x_{k+1} - F(x_k, u_{min(k, M-1)}) for k < P, over y = (x_0..x_P flat, u_0..u_{M-1} flat)."""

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
        rows = steps[:, None] * nx + np.arange(nx)  # (P, nx)
        nz = nx + nu
        # Jacobian: +I on x_{k+1}, then -dF/dz_k as a dense (nx, nz) block per step
        self._jac = (
            np.concatenate([rows.ravel(), np.repeat(rows.ravel(), nz)]),
            np.concatenate([(x_cols + nx).ravel(), np.tile(self.z_cols, (1, nx)).reshape(P, nx, nz).ravel()]),
        )
        # Hessian: lower triangles of the per-step (nz, nz) blocks; u_{M-1} is shared by the held steps,
        # so blocks overlap there and are summed into one pattern
        ii, jj = np.tril_indices(nz)
        r = np.maximum(self.z_cols[:, ii], self.z_cols[:, jj]).ravel()
        c = np.minimum(self.z_cols[:, ii], self.z_cols[:, jj]).ravel()
        keys, self._hess_slot = np.unique(r * self.n_inputs + c, return_inverse=True)
        self._hess = (keys // self.n_inputs, keys % self.n_inputs)
        self._tril = (ii, jj)

    def _split(self, y):
        y = np.asarray(y, dtype=float)
        x = y[: (self.P + 1) * self.nx].reshape(self.P + 1, *self.d.state_shape)
        moves = y[(self.P + 1) * self.nx :].reshape(self.M, self.nu)
        return x, moves[np.minimum(np.arange(self.P), self.M - 1)]

    def _residual_torch(self, y):
        """The whole residual vector as one torch function of y (for the dense reference)."""
        torch = self.torch
        x = y[: (self.P + 1) * self.nx].reshape(self.P + 1, *self.d.state_shape)
        moves = y[(self.P + 1) * self.nx :].reshape(self.M, self.nu)
        u = moves[torch.as_tensor(np.minimum(np.arange(self.P), self.M - 1))]
        return (x[1:] - self.d.network(x[:-1], u)).reshape(-1)

    def residuals(self, y):
        x, u = self._split(y)
        return (x[1:].reshape(self.P, -1) - self.d.values(x[:-1], u)).ravel()

    def jacobian_structure(self):
        return self._jac

    def jacobian(self, y):
        if self.dense:
            full = self.d.dense_jacobian(self._residual_torch, y)
            return full[self._jac]
        x, u = self._split(y)
        blocks = self.d.jacobians(x[:-1], u)  # (P, nx, nz)
        return np.concatenate([np.ones(self.P * self.nx), -blocks.ravel()])

    def hessian_structure(self):
        return self._hess

    def hessian(self, y, multipliers):
        if self.dense:
            return self.d.dense_hessian(self._residual_torch, y, multipliers)[self._hess]
        x, u = self._split(y)
        blocks = self.d.hessians(x[:-1], u, np.asarray(multipliers, dtype=float).reshape(self.P, self.nx))
        lower = -blocks[:, self._tril[0], self._tril[1]].ravel()  # the residual is x_{k+1} - F
        return np.bincount(self._hess_slot, weights=lower, minlength=len(self._hess[0]))


def _unique_rows(rows):
    """The distinct rows of an object array whose repeated rows are the same objects (held inputs)."""
    out = [rows[0]]
    for row in rows[1:]:
        if row[0] is not out[-1][0]:
            out.append(row)
    return np.stack(out)


class EFEEmbedding(Embedding):
    NAME = "efe"
    DESCRIPTION = (
        "the surrogate as external equations: values, Jacobian and Hessian from batched torch derivatives"
    )
    Config = EFEConfig
    PROVIDES = frozenset({"step-constraints", "rollout-model"})
    REQUIRES = frozenset({"surrogate"})
    REQUIRES_WITH = {"direct-transcription": frozenset({"external-functions"})}

    config: EFEConfig

    def derivatives(self, plant, surrogate):
        from .surrogate_derivatives import StepDerivatives

        return StepDerivatives(surrogate.description())

    def add_step_model(self, builder, plant, surrogate, x_next, x, u):
        moves = _unique_rows(u)
        if self.config.evaluator == "casadi":
            from .casadi_network import MXNetwork, NetworkEquations

            network = MXNetwork(surrogate.description())
            if hasattr(builder, "add_matrix_equations"):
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
            equations = HorizonEquations(
                self.derivatives(plant, surrogate), len(x), len(moves), self.config.derivatives == "dense"
            )
        inputs = np.concatenate([x[:1].ravel(), x_next.ravel(), moves.ravel()])
        builder.add_external_equations("efe", equations, inputs)

    def predict_step(self, plant, surrogate, x, u):
        return surrogate.predict(x, u)

    def rollout_model(self, plant, surrogate):
        from .surrogate_derivatives import DenseNetwork
        from .surrogate_rollout import SurrogateRollout

        return SurrogateRollout(DenseNetwork(surrogate.description().dense_equivalent()), plant.state_shape)
