"""Values and exact derivatives of a torch one-step surrogate, batched over the steps of a horizon.

The step map F(x_k, u_k) = x_{k+1} is the same network at every step, so the Jacobian of the
horizon's equations x_{k+1} - F(x_k, u_k) = 0 is block sparse and the Hessian of their
multiplier-weighted sum is block diagonal over steps. `StepDerivatives` computes every block at
once, layer by layer, from the network's own layers (convolutions stay convolutions):
- the Jacobian in forward mode: the tangents of the input are pushed through each layer's linear
  map and scaled by the activation's slope;
- the Hessian of lambda . F from the identity for networks of affine maps and elementwise
  activations: H = sum over layers of T_l^T diag(g_l * act''(zhat_l)) T_l, with T_l the tangents of
  the layer's pre-activations and g_l the adjoint of its output (one backward sweep);
- through the leading convolutions a state direction moves only the nodes of its receptive field,
  so directions far apart share one tangent (a column colouring, `Compression`): the B3 PICNN
  pushes 53 instead of 253 directions through its conv layers, and their Hessian terms are summed
  node by node, then scattered back to the pairs of directions.
This is many times cheaper than `vmap(jacrev)` / `vmap(hessian)` of the step, whose batched
reverse passes through a Conv1d fall back to slow loops. `dense_*` differentiate the whole
horizon at once with `torch.func` (the reference study's way) and are the reference the
structured results are checked against.
One `forward` pass gives the values and all that the Jacobian and the Hessian need (Ipopt asks for
all three at one point); the tensors live on `device`, and only the results cross back to numpy.

Imports torch at module level: import this module only inside methods.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch.func import grad, jacrev, jvp, vmap

from ..errors import UnsupportedNetworkError
from ..numerics.sparsity import greedy_colouring, shared_rows
from .description import conv1d, from_unit, to_unit


def _as_tensor(a, device=None):
    return torch.as_tensor(np.asarray(a, dtype=float), dtype=torch.float64, device=device)


def _per_step(tangents, P):
    """Tangents (n_dirs, ...) repeated for each of P steps: (P n_dirs, ...)."""
    return tangents.expand(P, *tangents.shape).reshape(P * len(tangents), *tangents.shape[1:])


def _input_weight(layer, device=None):
    """The layer's weight on the network input (a skip connection), as a tensor, or None."""
    return None if layer.input_weight is None else _as_tensor(layer.input_weight, device)


class DenseNetwork(torch.nn.Module):
    """The network of a flat, dense-only `NetworkDescription` (`dense_equivalent()`), as plain matrix products.

    The same function as the trained module to rounding; convolutions become banded matrices, whose
    derivatives batch under `vmap` (the sliding-window `unfold` of a Conv1d has no batching rule for
    its backward pass and falls back to a slow loop)."""

    def __init__(self, description, device=None):
        super().__init__()
        self.state_shape = tuple(description.state_shape)
        s = description.scaling
        self.lo = _as_tensor(np.concatenate([s.x_lo.ravel(), s.u_lo]), device)
        self.hi = _as_tensor(np.concatenate([s.x_hi.ravel(), s.u_hi]), device)
        self.out_lo, self.out_hi = _as_tensor(s.x_lo.ravel(), device), _as_tensor(s.x_hi.ravel(), device)
        self.weights = [_as_tensor(layer.weight, device) for layer in description.layers]
        self.biases = [_as_tensor(layer.bias, device) for layer in description.layers]
        self.input_weights = [_input_weight(layer, device) for layer in description.layers]
        self.layers = [
            layer
            if layer.norm is None
            else replace(
                layer,
                norm=replace(
                    layer.norm,
                    gamma=_as_tensor(layer.norm.gamma, device),
                    beta=_as_tensor(layer.norm.beta, device),
                ),
            )
            for layer in description.layers
        ]

    def forward(self, x, u):
        r = r0 = to_unit(torch.cat([x.flatten(1), u], dim=1), self.lo, self.hi)
        for w, b, w_in, layer in zip(self.weights, self.biases, self.input_weights, self.layers):
            r = r @ w.T + b
            if w_in is not None:
                r = r + r0 @ w_in.T
            r = layer.output(r)
        return from_unit(r, self.out_lo, self.out_hi).reshape(-1, *self.state_shape)


class Compression:
    """Which input directions share a tangent through the leading layers, and how to undo it.

    `patterns[l]` (n_z, rows of layer l) says which pre-activations of layer l a direction can move.
    Two directions share a colour only if they move no common pre-activation in any compressed
    layer, so every entry of a compressed tangent belongs to one direction. Compression stops at
    the first layer where it would keep more than half of the directions (a dense layer keeps all)."""

    def __init__(self, patterns: list[np.ndarray], device=None):
        n_z = len(patterns[0])
        self.device = device
        self.colours, self.n_layers = np.arange(n_z), 0
        conflicts = np.zeros((n_z, n_z), dtype=bool)
        for pattern in patterns:
            conflicts |= shared_rows(pattern.T)
            colours = greedy_colouring(conflicts)
            if colours.max() + 1 > n_z // 2:
                break
            self.colours, self.n_layers = colours, self.n_layers + 1
        self.n_colours = int(self.colours.max()) + 1
        self.seed = torch.zeros((n_z, self.n_colours), dtype=torch.float64, device=device)
        self.seed[np.arange(n_z), self.colours] = 1.0
        self.blocks = [self._blocks(pattern) for pattern in patterns[: self.n_layers]]
        self.hessian_pairs = [self._pairs(sets) for _, sets in self.blocks]
        if self.n_layers:
            self.mask = torch.as_tensor(patterns[self.n_layers - 1], dtype=torch.float64, device=device)

    def _blocks(self, pattern):
        """The rows of one layer grouped by the set of directions that move them (for a conv layer:
        the channels of one node), padded to one size with an extra zero row; and those sets."""
        n_rows = pattern.shape[1]
        sets, group = np.unique(pattern.T, axis=0, return_inverse=True)
        members = [np.flatnonzero(group.ravel() == b) for b in range(len(sets))]
        rows = np.full((len(sets), max(len(m) for m in members)), n_rows)
        for b, m in enumerate(members):
            rows[b, : len(m)] = m
        return torch.as_tensor(rows, device=self.device), sets

    def _pairs(self, sets):
        """Where each block's (colour, colour) product goes in the (direction, direction) Hessian."""
        n_z, nc, src, dst = sets.shape[1], self.n_colours, [], []
        for b, directions in enumerate(sets):
            d = np.flatnonzero(directions)
            c = self.colours[d]
            src.append(((b * nc + c[:, None]) * nc + c[None, :]).ravel())
            dst.append((d[:, None] * n_z + d[None, :]).ravel())
        return (
            torch.as_tensor(np.concatenate(src), device=self.device),
            torch.as_tensor(np.concatenate(dst), device=self.device),
        )

    def _by_block(self, layer, values):
        """values (P, n, rows) -> (P, blocks, n, block size), the padding row zero."""
        rows = self.blocks[layer][0]
        padded = torch.cat([values, values.new_zeros(*values.shape[:2], 1)], dim=2)
        return padded[:, :, rows].transpose(1, 2)

    def expand(self, tangents, P):
        """The last compressed layer's output tangents, (P n_colours, ...) -> (P n_z, ...)."""
        t = tangents.reshape(P, self.n_colours, -1)[:, self.colours] * self.mask
        return t.reshape(P * len(self.colours), *tangents.shape[1:])

    def add_hessian_term(self, layer, t_hat, weights, hess):
        """hess (P, n_z, n_z) += T^T diag(weights) T, from compressed tangents t_hat (P, n_colours, rows)."""
        P = len(weights)
        t = self._by_block(layer, t_hat)
        w = self._by_block(layer, weights[:, None, :])
        products = (t * w) @ t.transpose(2, 3)  # (P, blocks, n_colours, n_colours)
        src, dst = self.hessian_pairs[layer]
        hess.view(P, -1).index_add_(1, dst, products.reshape(P, -1)[:, src])


class StepForward:
    """One point's forward pass, kept for its Jacobians and Hessian: the outputs `values` (P, n_x), the
    input tangents pushed to the output `tangents`, and per layer the pre-activations' tangents with
    the activation's slope and curvature there."""

    def __init__(self, values, tangents, layers):
        self.values, self.tangents, self.layers = values, tangents, layers


class StepDerivatives:
    """F(x (B, fields, nodes), u (B, inputs)) -> x_next for a `NetworkDescription`, with its exact
    per-step Jacobians and Hessians computed layer by layer in float64, on `device`."""

    def __init__(self, description, device="cpu"):
        self.description, self.device = description, torch.device(device)
        #: whether the blocks can be computed layer by layer: elementwise activations only (a layer
        #: normalization mixes a layer's values; `dense_*` differentiate such a network)
        self.structured = all(layer.norm is None for layer in description.layers)
        device = self.device
        self.network = DenseNetwork(description.dense_equivalent(), device)  # for the dense reference
        self.state_shape = tuple(description.state_shape)
        self.n_x = int(np.prod(self.state_shape))
        self.n_u = description.n_inputs
        self.n_z = self.n_x + self.n_u
        s = description.scaling
        self.x_lo, self.x_hi = _as_tensor(s.x_lo, device), _as_tensor(s.x_hi, device)
        self.u_lo, self.u_hi = _as_tensor(s.u_lo, device), _as_tensor(s.u_hi, device)
        self.out_lo, self.out_hi = self.x_lo.reshape(-1), self.x_hi.reshape(-1)
        self.out_scale = (self.out_hi - self.out_lo) / 2
        self.layers = [
            (layer.kind, _as_tensor(layer.weight, device), _as_tensor(layer.bias, device), layer.activation)
            for layer in description.layers
        ]
        self.input_weights = [_input_weight(layer, device) for layer in description.layers]
        self.input_tangents = self._input_tangents()
        self.compression = Compression(self._patterns(), device)
        seed = self.compression.seed.T @ self.input_tangents.reshape(self.n_z, -1)
        self.seed_tangents = seed.reshape(-1, *self.input_tangents.shape[1:])

    def tensor(self, a):
        """A numpy array as a float64 tensor on this device (a copy: CasADi's buffers are read-only)."""
        return torch.from_numpy(np.array(a, dtype=float)).to(self.device)

    def _input(self, x, u):
        """The network input r0 of states (B, fields, nodes) and inputs (B, n_u)."""
        xs, us = to_unit(x, self.x_lo, self.x_hi), to_unit(u, self.u_lo, self.u_hi)
        if self.description.layout == "flat":
            return torch.cat([xs.flatten(1), us], dim=1)
        return torch.cat([xs, us[:, :, None].expand(-1, -1, self.state_shape[1])], dim=1)

    def _input_tangents(self):
        """d r0 / d z for every direction of z = (x flat, u): shaped (n_z, *r0 shape)."""
        eye = torch.eye(self.n_z, dtype=torch.float64, device=self.device)
        x_dirs = eye[:, : self.n_x].reshape(self.n_z, *self.state_shape)
        u_dirs = eye[:, self.n_x :]
        xs = 2 * x_dirs / (self.x_hi - self.x_lo)
        us = 2 * u_dirs / (self.u_hi - self.u_lo)
        if self.description.layout == "flat":
            return torch.cat([xs.flatten(1), us], dim=1)
        return torch.cat([xs, us[:, :, None].expand(-1, -1, self.state_shape[1])], dim=1)

    def _patterns(self):
        """Which pre-activations of each layer every input direction can move: the tangents'
        structure, propagated with the weights' magnitudes so that no terms cancel."""
        pattern = r0 = (self.input_tangents != 0).double()
        patterns = []
        for (kind, weight, _, _), w_in in zip(self.layers, self.input_weights):
            moved = self._linear(kind, weight.abs(), pattern)
            if w_in is not None:
                moved = moved + r0 @ w_in.abs().T
            pattern = (moved > 0).double()
            patterns.append(pattern.reshape(self.n_z, -1).cpu().numpy().astype(bool))
        return patterns

    @staticmethod
    def _linear(kind, weight, r, bias=None):
        """The layer's affine map on a batch r (linear only where bias is None)."""
        if kind == "conv1d":
            return conv1d(r, weight, bias)
        return r.flatten(1) @ weight.T if bias is None else torch.addmm(bias, r.flatten(1), weight.T)

    @staticmethod
    def _linear_transpose(kind, weight, g, input_shape):
        if kind == "conv1d":
            return torch.nn.functional.conv_transpose1d(g, weight)
        return (g @ weight).reshape(-1, *input_shape)

    @torch.no_grad()
    def forward(self, z) -> StepForward:
        """The forward pass at z (P, n_z) on this device, with everything the Jacobians and the Hessian need."""
        if not self.structured:
            raise UnsupportedNetworkError(
                "the structured derivatives take elementwise activations only, not a layer normalization"
            )
        P, compression = len(z), self.compression
        x, u = z[:, : self.n_x].reshape(P, *self.state_shape), z[:, self.n_x :]
        r = r0 = self._input(x, u)
        n_dirs = compression.n_colours
        tangents = r0_tangents = _per_step(self.seed_tangents, P)
        layers = []
        for i, ((kind, weight, bias, activation), w_in) in enumerate(zip(self.layers, self.input_weights)):
            shape = r.shape[1:]
            zhat = self._linear(kind, weight, r, bias)
            if i == compression.n_layers and n_dirs != self.n_z:
                tangents, n_dirs = compression.expand(tangents, P), self.n_z
                r0_tangents = _per_step(self.input_tangents, P)
            t_hat = self._linear(kind, weight, tangents)
            if w_in is not None:  # the network input's term, in the same (compressed or not) directions
                zhat = zhat + r0 @ w_in.T
                t_hat = t_hat + r0_tangents @ w_in.T
            if activation is None:
                r, tangents, slope, curvature = zhat, t_hat, None, None
            else:
                r, slope, curvature = activation.with_derivatives(zhat)
                tangents = (t_hat.reshape(P, n_dirs, -1) * slope.reshape(P, 1, -1)).reshape(t_hat.shape)
            layers.append((shape, t_hat, slope, curvature))
        if n_dirs != self.n_z:
            tangents = compression.expand(tangents, P)
        values = from_unit(r.reshape(P, -1), self.out_lo, self.out_hi)
        return StepForward(values, tangents, layers)

    @torch.no_grad()
    def directional(self, z, directions=None):
        """x_{k+1} at one point z (n_z,) and its derivatives along `directions` (n_dirs, n_z), forward
        mode layer by layer as in `forward` but in the caller's directions (a rollout's sensitivities
        to its inputs, a few directions per step rather than all n_z): ((n_x,), (n_dirs, n_x)), the
        second None without directions (the value alone, cheaper than the dense equivalent's)."""
        x, u = z[None, : self.n_x].reshape(1, *self.state_shape), z[None, self.n_x :]
        r = r0 = self._input(x, u)
        tangents = r0_tangents = None
        if directions is not None:
            tangents = r0_tangents = (directions @ self.input_tangents.reshape(self.n_z, -1)).reshape(
                len(directions), *r0.shape[1:]
            )
        for (kind, weight, bias, activation), w_in in zip(self.layers, self.input_weights):
            zhat = self._linear(kind, weight, r, bias)
            t_hat = None if tangents is None else self._linear(kind, weight, tangents)
            if w_in is not None:
                zhat = zhat + r0 @ w_in.T
                t_hat = None if t_hat is None else t_hat + r0_tangents @ w_in.T
            if activation is None:
                r, tangents = zhat, t_hat
            elif t_hat is None:
                r = activation.torch(zhat)
            else:
                r, slope, _ = activation.with_derivatives(zhat)
                tangents = t_hat * slope
        values = from_unit(r.reshape(1, -1), self.out_lo, self.out_hi)[0]
        if tangents is None:
            return values, None
        return values, tangents.reshape(len(directions), -1) * self.out_scale

    def jacobians(self, forward: StepForward):
        """d x_{k+1} / d (x_k, u_k) for every step, a (P, n_x, n_x + n_u) tensor."""
        P = len(forward.values)
        return forward.tangents.reshape(P, self.n_z, self.n_x).transpose(1, 2) * self.out_scale[:, None]

    @torch.no_grad()
    def hessians(self, forward: StepForward, multipliers):
        """d^2 (lambda_k . x_{k+1}) / d (x_k, u_k)^2 for every step, a (P, n_z, n_z) tensor; `multipliers`
        (P, n_x) a tensor on this device."""
        P, compression = len(multipliers), self.compression
        g = (multipliers.reshape(P, -1) * self.out_scale).reshape(P, *forward.tangents.shape[1:])
        hess = torch.zeros((P, self.n_z, self.n_z), dtype=torch.float64, device=self.device)
        dense_t, dense_w = [], []  # uncompressed layers: one batched product for all of them
        for i in reversed(range(len(self.layers))):
            kind, weight = self.layers[i][:2]
            shape, t_hat, slope, curvature = forward.layers[i]
            if slope is not None:
                weights = (g * curvature).reshape(P, -1)
                if i < compression.n_layers:
                    compression.add_hessian_term(
                        i, t_hat.reshape(P, compression.n_colours, -1), weights, hess
                    )
                else:
                    dense_t.append(t_hat.reshape(P, self.n_z, -1))
                    dense_w.append(weights)
                g = g * slope
            if i:
                g = self._linear_transpose(kind, weight, g, shape)
        if dense_t:
            t = torch.cat(dense_t, dim=2) if len(dense_t) > 1 else dense_t[0]
            w = torch.cat(dense_w, dim=1) if len(dense_w) > 1 else dense_w[0]
            hess += (t * w[:, None, :]) @ t.transpose(1, 2)
        return hess

    # ---- the paper's way: derivatives of the whole horizon's residual vector --------------
    #: directions per vectorized pass: bounds the reference's memory (Benchmark 3 at P = 30 would
    #: otherwise hold some 19 GB of intermediate values at once) without changing what it computes
    DENSE_CHUNK = 512

    def dense_jacobian(self, residual, y) -> np.ndarray:
        """jacrev of residual(y) over the full variable vector y."""
        return jacrev(residual, chunk_size=self.DENSE_CHUNK)(self.tensor(y)).cpu().numpy()

    def dense_hessian(self, residual, y, multipliers) -> np.ndarray:
        """The Hessian of lambda . residual over all of y, a chunk of rows at a time (forward over reverse)."""
        lam, y = self.tensor(multipliers), self.tensor(y)
        gradient = grad(lambda v: torch.dot(lam, residual(v)))
        rows = vmap(lambda direction: jvp(gradient, (y,), (direction,))[1])
        n, chunks = len(y), []
        for start in range(0, n, self.DENSE_CHUNK):
            index = torch.arange(start, min(start + self.DENSE_CHUNK, n), device=self.device)
            directions = torch.zeros((len(index), n), dtype=torch.float64, device=self.device)
            directions[torch.arange(len(index), device=self.device), index] = 1.0
            chunks.append(rows(directions))
        return torch.cat(chunks).cpu().numpy()
