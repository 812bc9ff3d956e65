"""Full-space activation constraints for OMLT, written from the description's `Activation`s.

OMLT's smooth full-space formulation knows linear, tanh, sigmoid and softplus only, and its
activation hook is keyed by a layer's name string, so it cannot see a parameter such as
LeakyReLU's slope. The constraints here take each layer's `Activation` (alpha included) from a
mapping of OMLT layers, and are registered with OMLT's formulation machinery under every name of
`activations.NAMES` (`omlt_layers.full_space_formulation`):

- smooth activations (tanh, sigmoid, softplus, silu): z = act(ẑ), one equality per neuron;
- relu, leaky_relu, elu: a variable p = max(ẑ, 0) per neuron, written as the complementarity
  p ≥ 0 (its bound), p − ẑ ≥ 0, p (p − ẑ) ≤ 0 — what OMLT's `ComplementarityReLUActivation` gives
  after Pyomo's `mpec.simple_nonlinear`, written directly as plain constraints so that every
  backend reads it — and z a smooth function of ẑ and p (`Activation.pyomo` with `positive=p`):
  relu z = p, leaky_relu z = αẑ + (1 − α)p, elu z = p + α(exp(ẑ − p) − 1). Every row is then
  twice differentiable; the kink has moved into the complementarity, which an interior-point
  solver handles by its bound relaxation.

z and p get their ranges over ẑ's bounds (`Activation.interval`), so the next layer is bounded too.
"""

from __future__ import annotations

import numpy as np


def has_positive_part(activation) -> bool:
    """Whether a layer with this activation gets the variable p = max(ẑ, 0) in full space."""
    return activation is not None and not activation.smooth


def _bound(variables, lo, hi):
    for v, low, high in zip(variables, lo, hi):
        v.setlb(float(low) if np.isfinite(low) else None)
        v.setub(float(high) if np.isfinite(high) else None)


def activation_constraint(activations):
    """OMLT's activation-constraint callback for `activations` (id of an OMLT layer -> `Activation`)."""
    import pyomo.environ as pyo

    def constrain(net_block, net, layer_block, layer):
        activation, index = activations[id(layer)], layer.output_indexes
        lo = np.array([-np.inf if v.lb is None else v.lb for v in layer_block.zhat.values()])
        hi = np.array([np.inf if v.ub is None else v.ub for v in layer_block.zhat.values()])
        bounded = np.isfinite(lo) & np.isfinite(hi)
        z_lo, z_hi = np.full_like(lo, -np.inf), np.full_like(hi, np.inf)
        z_lo[bounded], z_hi[bounded] = activation.interval(lo[bounded], hi[bounded])
        _bound(layer_block.z.values(), z_lo, z_hi)
        if activation.smooth:
            layer_block.activation = pyo.Constraint(
                index, rule=lambda b, *j: b.z[j] == activation.pyomo(b.zhat[j])
            )
            return
        layer_block.p = pyo.Var(index, initialize=0)
        _bound(layer_block.p.values(), np.maximum(lo, 0.0), np.maximum(hi, 0.0))
        layer_block.p_above_zhat = pyo.Constraint(index, rule=lambda b, *j: b.p[j] - b.zhat[j] >= 0)
        layer_block.p_complementarity = pyo.Constraint(
            index, rule=lambda b, *j: b.p[j] * (b.p[j] - b.zhat[j]) <= 0
        )
        layer_block.activation = pyo.Constraint(
            index, rule=lambda b, *j: b.z[j] == activation.pyomo(b.zhat[j], positive=b.p[j])
        )

    return constrain
