"""What the network embeddings (efe, ece-fs, ece-rs) do with a kinked network, and their shared options.

Every network embedding asks `NetworkEmbedding.network(surrogate)` for the network it writes: the
surrogate's own description, or with `kinks = "smooth"` (the default) and a ReLU-family layer, that
network smoothed (`networks.smoothing`) at the `kink_sharpness` given, or at the least sharp one
whose measured difference to the user's network stays within `kink_tolerance` of each state's range.
`kinks = "exact"` keeps the kinks: ece-fs then holds each max(z, 0) by a complementarity (the exact
network; Pyomo backends), efe and ece-rs hand Ipopt the one-sided derivatives. What was done is in
`summary.json["network"]["embedding"]` (docs/bring-your-own-network.md, "ReLU-family networks").
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..errors import ConfigError
from ..interfaces.component import ComponentConfig
from ..networks import smoothing

#: measured on Benchmark 1 with ReLU and LeakyReLU networks (benchmarks/bench_kinked_networks.py,
#: docs/bring-your-own-network.md): half a percent of each state's range, a third of such a network's
#: own error against the plant, took a ReLU 24-24 network to 0.9-1.6x a tanh one's time per solve in
#: every embedding; 1e-3 asks for a sharpness 4x higher and took it to 5-8x
DEFAULT_KINK_TOLERANCE = 5e-3


def refuse_gauss_newton_on_stages(embedding: str, builder) -> None:
    """A Gauss–Newton Hessian is refused on a stage-structured builder: fatrop stopped with its return
    flag 2 after 37-75 iterations on every Benchmark 1 solve (efe and ece-rs alike); casadi-rti uses
    the objective's Hessian whatever the embedding's option."""
    if "stage-structure" in builder.PROVIDES:
        raise ConfigError(
            f"{embedding}'s hessian = 'gauss-newton' on a stage-structured solver: fatrop stops with its "
            "return flag 2 there; use hessian = 'exact' (casadi-rti is Gauss-Newton without the option)"
        )


def hessian_option():
    """The `hessian` option of the reduced-space network embeddings (efe, ece-rs)."""
    return Field(
        "exact",
        description="gauss-newton: the Lagrangian's Hessian without the network's second derivatives "
        "(the objective's only); the optimum is the same, the iterations may differ",
    )


class NetworkOptions(ComponentConfig):
    """The options every network embedding takes."""

    kinks: Literal["smooth", "exact"] = Field(
        "smooth",
        description="ReLU-family layers: smooth (max(z, 0) replaced by log(1 + exp(s z))/s, twice "
        "differentiable, what Ipopt converges on) or exact (ece-fs: a complementarity per neuron; efe, "
        "ece-rs: one-sided derivatives, which often hit max_iter)",
    )
    kink_sharpness: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="s of the smoothing (at most log(2)/s per neuron from max(z, 0)); default: the least "
        "sharp one whose measured difference stays within kink_tolerance",
    )
    kink_tolerance: float = Field(
        DEFAULT_KINK_TOLERANCE,
        gt=0,
        allow_inf_nan=False,
        description="the largest difference of the smoothed network's x_{k+1} to the exact one at random "
        "points of the training box, as a share of each state's range (when kink_sharpness is not set)",
    )


class NetworkEmbedding:
    """What efe, ece-fs and ece-rs share: the network they write (`network`), chosen once per
    description, and what was done to it (`build_record`)."""

    config: NetworkOptions
    _exact = None
    _written = None
    _record: dict = {}

    def network(self, surrogate):
        """The description to write for `surrogate`: its own, or smoothed as the options say."""
        exact = surrogate.description()
        if self._exact is not None and _same_network(exact, self._exact):
            return self._written
        o = self.config
        if o.kinks == "exact" or not smoothing.is_kinked(exact):
            written, record = exact, ({"kinks": "exact"} if smoothing.is_kinked(exact) else {})
        else:
            found = (
                smoothing.measure(exact, o.kink_sharpness)
                if o.kink_sharpness is not None
                else smoothing.choose_sharpness(exact, o.kink_tolerance)
            )
            written, record = smoothing.smoothed(exact, found.sharpness), found.as_dict()
        self._exact, self._written, self._record = exact, written, record
        return written

    def exact_network(self, surrogate):
        """The surrogate's own description, unsmoothed (what `network` started from)."""
        self.network(surrogate)
        return self._exact

    def build_record(self) -> dict:
        return dict(self._record)


def _same_network(a, b) -> bool:
    """Two descriptions of one network (a pinn describes itself anew on each call)."""
    if a is b:
        return True

    def same(x, y):
        return (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))

    return len(a.layers) == len(b.layers) and all(
        x.activation == y.activation
        and same(x.weight, y.weight)
        and same(x.bias, y.bias)
        and same(x.input_weight, y.input_weight)
        for x, y in zip(a.layers, b.layers)
    )
