"""Networks trained elsewhere: the built-in `onnx` surrogate, and `from_torch` for a live torch module.

Both read the network into the library's layer description (`networks.onnx_reader`), so every
embedding (explicit constraints, external functions with structured derivatives, single shooting)
takes it as it takes a network the library trained. A torch module goes through its ONNX export
(`networks.torch_reader`) and the same reader, and the result is compared with the module itself; an ONNX file is compared with ONNX Runtime when it is
installed. Either comparison failing stops the bind: the reading would be wrong.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from ..errors import ConfigError, ModelFileError, NotBoundError, UnsupportedNetworkError, first_line
from ..interfaces.component import Availability, modules_available
from ..interfaces.plant import Plant
from ..interfaces.surrogate import NetworkSurrogateConfig, Surrogate, batched
from ..networks.description import NetworkDescription
from ..user_files import read_bytes

#: random points per agreement check, and its tolerance relative to the output's size (float64 graphs;
#: a float32 graph is compared to the precision of float32)
CHECK_POINTS, CHECK_RTOL, CHECK_RTOL_FLOAT32 = 8, 1e-9, 1e-4
#: the tolerance against a run of a float64 graph whose activations or layer norms carry float attributes
#: (ONNX stores them in float32: ELU's 0.7 runs as 0.699999988, which the reader reads as the module's
#: 0.7) or that ran on ONNX's reference evaluator (float32 constants inside some of its kernels, e.g.
#: Gelu's, which two layer norms amplify to 1e-7); a misreading is off by far more
CHECK_RTOL_ATTRIBUTES = 1e-6


class OnnxSurrogateConfig(NetworkSurrogateConfig):
    model: str | None = Field(
        None, description="the .onnx file (required, unless the surrogate comes from from_torch)"
    )
    residual: bool = Field(False, description="the network gives x_{k+1} - x_k instead of x_{k+1}")
    state_input: str | None = Field(
        None, description="two-input layout: the graph input holding the state (batch, fields, nodes)"
    )
    control_input: str | None = Field(
        None, description="two-input layout: the graph input holding the plant inputs (batch, n_inputs)"
    )
    check_runtime: bool = Field(
        True, description="compare the reading with ONNX Runtime at random points when binding (if installed)"
    )
    input_order: list[Literal["x", "u"]] | list[int] | None = Field(
        None,
        description='flat layout: what the graph input holds, ["x", "u"] (the default), ["u", "x"], or a '
        "permutation of 0 .. n_states + n_inputs - 1 (entry j holds value j of [x flattened, u])",
    )
    plant_tolerance: float = Field(
        0.1,
        gt=0,
        allow_inf_nan=False,
        description="refuse a network whose one-step prediction is further from the plant's own step than "
        "this, per field (RMS at random points of the training box, as a share of the field's range)",
    )

    @model_validator(mode="after")
    def _both_or_neither(self):
        if (self.state_input is None) != (self.control_input is None):
            raise ValueError("give both state_input and control_input (the two-input layout), or neither")
        if self.input_order is not None and self.state_input is not None:
            raise ValueError("input_order is for the flat layout; the two-input layout names its inputs")
        return self


class OnnxSurrogate(Surrogate):
    NAME = "onnx"
    DESCRIPTION = "a feed-forward network from an ONNX file (or a torch module, via from_torch), plant units"
    Config = OnnxSurrogateConfig

    config: OnnxSurrogateConfig

    @classmethod
    def model_for(cls, plant_cls):
        return Availability(False, "needs a user's ONNX file: option `model` (--surrogate-model PATH)")

    def __init__(
        self,
        config=None,
        *,
        graph: bytes | None = None,
        source: str | None = None,
        reference=None,
        reference_rtol: float = CHECK_RTOL,
    ):
        """`graph`, `source`, `reference` and `reference_rtol` come from `from_torch`: the exported
        graph, what it was exported from, a function computing the module's own output (x, u) ->
        x_{k+1}, and the tolerance of that comparison (the precision of the module's float type)."""
        super().__init__(config)
        self._graph, self._source, self._reference = graph, source, reference
        self._reference_rtol = reference_rtol
        self._description: NetworkDescription | None = None
        self._sha256 = None
        self._record: dict = {}

    @classmethod
    def available(cls):
        return modules_available("onnx", hint="pip install 'surrogate-nmpc[onnx]'")

    def _read_graph(self) -> tuple[bytes, str, Path | None]:
        """The graph's bytes, what they came from, and the folder its external data is read from
        (None for a graph given as bytes)."""
        if self._graph is not None:
            return self._graph, self._source, None
        if self.config.model is None:
            raise ModelFileError("surrogate 'onnx' needs option `model`: the path of a .onnx file")
        path = Path(self.config.model)
        return read_bytes(path, "surrogate 'onnx': model file", error=ModelFileError), str(path), path.parent

    def bind(self, plant) -> None:
        import onnx

        data, source, folder = self._read_graph()
        try:
            model = onnx.load_from_string(data)
        except Exception as exc:  # protobuf's DecodeError and friends
            raise ModelFileError(f"surrogate 'onnx': {source} is not an ONNX model ({exc})") from None
        from ..networks.onnx_reader import describe_onnx, load_tensor_data
        from ..networks.onnx_writer import in_plant_units

        c = self.config
        try:  # a file `surrogate-nmpc export` wrote is in scaled units: read through its scaling
            exported = in_plant_units(model, None if self._graph is not None else source)
        except ModelFileError as exc:
            raise ModelFileError(f"surrogate 'onnx': {exc}") from None
        if exported is not model and (c.residual or c.state_input is not None):
            raise ConfigError(
                f"surrogate 'onnx': {source} is a surrogate-nmpc export (the next state from one flat "
                "input); options residual, state_input and control_input do not apply to it"
            )
        model = exported

        def describe(**changes):
            options = {
                "residual": c.residual,
                "state_input": c.state_input,
                "control_input": c.control_input,
                "input_order": c.input_order,
                **changes,
            }
            return describe_onnx(model, plant, **options)

        try:
            load_tensor_data(model, folder)
            description = describe()
        except UnsupportedNetworkError as exc:
            raise UnsupportedNetworkError(f"surrogate 'onnx' from {source}: {exc}") from None
        self._description, self._sha256 = description, hashlib.sha256(data).hexdigest()
        self._record = {"reading": self._check(model, plant, source)}
        self._record["plant"] = self._check_against_plant(plant, source, describe, exported is not model)

    def _check_against_plant(self, plant, source, describe, exported: bool) -> dict:
        """The one-step prediction against the plant's own step (`plant_check`), refused above
        `plant_tolerance` with the reading that would fit, where one does (input order, residual)."""
        from .plant_check import PLANT_CHECK_POINTS, describe_errors, field_errors, plant_points

        c = self.config
        x, u, expected = plant_points(plant)
        errors = field_errors(self._bound().evaluate(x, u), expected, plant)
        record = {"rms_of_range": errors, "points": PLANT_CHECK_POINTS, "tolerance": c.plant_tolerance}
        if max(errors.values()) <= c.plant_tolerance:
            return record
        alternatives: dict[str, dict] = {} if exported else {"residual": {"residual": not c.residual}}
        if c.state_input is None and not exported:
            alternatives["input_order"] = {
                "input_order": ["x", "u"] if c.input_order == ["u", "x"] else ["u", "x"]
            }
        fits = []
        for changes in alternatives.values():
            try:
                other = field_errors(describe(**changes).evaluate(x, u), expected, plant)
            except UnsupportedNetworkError:
                continue
            if max(other.values()) <= c.plant_tolerance:
                ((key, value),) = changes.items()
                fits.append(
                    f"with {key} = {json.dumps(value)} it is {describe_errors(other)}: set that option"
                )
        units = ", ".join(f"{field} in {plant.UNITS.get(field, '?')}" for field in plant.FIELDS)
        why = (
            "; ".join(fits)
            if fits
            else f"likely causes: the graph input's order (input_order), units other than the plant's ({units}), "
            "or x_k added twice (residual)"
        )
        raise UnsupportedNetworkError(
            f"surrogate 'onnx' from {source}: its one-step prediction is off the plant's own step by "
            f"{describe_errors(errors)} of each field's range (RMS at {PLANT_CHECK_POINTS} random points of the "
            f"training box; plant_tolerance {c.plant_tolerance:g}); {why}. Raise plant_tolerance to bind it anyway"
        )

    def bind_record(self) -> dict:
        """The reading's agreement with the module or ONNX Runtime, and the one-step error against the plant."""
        return dict(self._record)

    def _check(self, model, plant, source):
        """The reading against the module itself (from_torch) or the graph run by ONNX Runtime (a file),
        state by state relative to the state's range."""
        rng = np.random.default_rng(0)
        s = self._description.scaling
        x = rng.uniform(s.x_lo, s.x_hi, (CHECK_POINTS, *plant.state_shape))
        u = rng.uniform(s.u_lo, s.u_hi, (CHECK_POINTS, plant.n_inputs))
        if self._reference is not None:
            expected, rtol, against = self._reference(x, u), self._reference_rtol, "the torch module"
        elif self.config.check_runtime:
            expected, rtol, against = self._graph_output(model, x, u, source)
            if expected is None:
                return {"against": None}
        else:
            return {"against": None}
        gap = np.abs(self._description.evaluate(x, u) - expected).max(axis=0) / (s.x_hi - s.x_lo)
        record = {"against": against, "largest_gap_of_range": float(gap.max()), "tolerance": rtol}
        if not gap.max() <= rtol:
            field, node = np.unravel_index(np.argmax(gap), gap.shape)
            raise UnsupportedNetworkError(
                f"surrogate 'onnx' from {source}: the network as read differs from {against} by {gap.max():.3g} "
                f"of the state's range (field {plant.FIELDS[field]!r}, node {node}; tolerance {rtol:g}) at random "
                "points in the training box; the graph does something the reader does not capture"
            )
        return record

    def _graph_output(self, model, x, u, source):
        """(x_{k+1} by running the graph, the tolerance for its float type, what ran it): ONNX Runtime, or
        ONNX's reference evaluator where Runtime has no kernel (float64 Conv); one point per run, so a
        graph exported with a fixed batch size runs too. (None, ...) with a warning if neither runs it."""
        from ..networks.onnx_reader import graph_inputs

        inputs = graph_inputs(model)
        float32 = any(i.type.tensor_type.elem_type == 1 for i in inputs)
        dtype = np.float32 if float32 else np.float64
        c = self.config
        if c.state_input is None:
            from ..networks.onnx_reader import flat_input_columns

            columns = flat_input_columns(c.input_order, x[0].size, u.shape[1])
            feeds = [
                {
                    inputs[0].name: np.concatenate([xi.reshape(1, -1), ui[None]], axis=1)[:, columns].astype(
                        dtype
                    )
                }
                for xi, ui in zip(x, u)
            ]
        else:
            feeds = [
                {c.state_input: xi[None].astype(dtype), c.control_input: ui[None].astype(dtype)}
                for xi, ui in zip(x, u)
            ]
        reasons = []
        for against, make_runner in self._graph_runners(model):
            try:
                run = make_runner()
                out = np.concatenate([np.asarray(run(feed), dtype=float).reshape(1, -1) for feed in feeds])
            except Exception as exc:  # no kernel for an operator, a batch size fixed at another value, ...
                reasons.append(f"{against}: {first_line(exc) or type(exc).__name__}")
                continue
            out = out.reshape(x.shape)
            if float32:
                rtol = CHECK_RTOL_FLOAT32
            elif against != "ONNX Runtime" or _float_activation_attributes(model):
                rtol = CHECK_RTOL_ATTRIBUTES
            else:
                rtol = CHECK_RTOL
            return (out + x if c.residual else out), rtol, against
        warnings.warn(
            f"surrogate 'onnx' from {source}: nothing here runs the graph, so the agreement check is skipped "
            f"({'; '.join(reasons)})",
            stacklevel=4,
        )
        return None, None, None

    @staticmethod
    def _graph_runners(model):
        """(name, a maker of feed -> first output) of what can run the graph here, fastest first; the
        runner (a session, an evaluator) is made once, and making it may itself fail (no kernel)."""
        if modules_available("onnxruntime"):

            def runtime():
                import onnxruntime

                session = onnxruntime.InferenceSession(
                    model.SerializeToString(), providers=["CPUExecutionProvider"]
                )
                return lambda feed: session.run(None, feed)[0]

            yield "ONNX Runtime", runtime

        def reference():
            from onnx.reference import ReferenceEvaluator

            evaluator = ReferenceEvaluator(model)
            return lambda feed: evaluator.run(None, feed)[0]

        yield "ONNX's reference evaluator", reference

    def _bound(self):
        if self._description is None:
            raise NotBoundError("surrogate 'onnx' is used before `bind(plant)` read its network")
        return self._description

    def bound_model(self) -> dict:
        self._bound()
        return {
            "file": self.config.model,
            "source": self._source or self.config.model,
            "onnx_sha256": self._sha256,
        }

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        d = self._bound()
        x, u, batch = batched(self.NAME, x, u, d.state_shape, d.n_inputs)
        return d.evaluate(x, u).reshape(*batch, *d.state_shape)

    def description(self):
        """The network as plain numpy layers (see `networks.description`)."""
        return self._bound()


def _float_activation_attributes(model) -> bool:
    """Whether an activation or layer norm node of the graph has a float attribute (stored in float32)."""
    from ..networks.onnx_reader import ACTIVATION_OPS

    return any(
        (node.op_type in ACTIVATION_OPS or node.op_type == "LayerNormalization")
        and any(a.type == a.FLOAT for a in node.attribute)
        for node in model.graph.node
    )


def from_torch(
    module,
    plant,
    *,
    residual: bool = False,
    layout: Literal["flat", "two-input"] = "flat",
    input_order=None,
    **options,
):
    """A bound `onnx` surrogate of a feed-forward torch module for `plant`, for `build(config, surrogate=...)`.

    layout "flat": module(v) with v (batch, n_states + n_inputs) = [x flattened fields x nodes, u]
    (or in `input_order`: ["u", "x"], or a permutation, as the `onnx` surrogate's option);
    "two-input": module(x, u) with x (batch, fields, nodes), u (batch, n_inputs). Either returns
    x_{k+1} (or x_{k+1} - x_k with `residual`), n_states values per row, plant units. The module is
    read through its ONNX export, then compared with itself at random points (a float32 module to
    the precision of float32; its weights are read exactly, in float64). `plant` is a plant instance,
    or a plant class for one with its default options (`build` binds the surrogate again to the
    experiment's own plant); the package's `from_torch` also takes a registered name (`"b1"`).
    `options`: the `onnx` surrogate's other options (`plant_tolerance`, `torch_threads`)."""
    from ..networks.torch_reader import torch_graph

    if isinstance(plant, type) and issubclass(plant, Plant):
        plant = plant()
    if not isinstance(plant, Plant):
        raise ConfigError(
            "from_torch: plant must be a Plant instance, a Plant class or a plant's name such as 'b1', "
            f"got {type(plant).__name__}"
        )

    if input_order is not None and layout != "flat":
        raise ConfigError("from_torch: input_order is for the flat layout; the two-input layout takes (x, u)")
    read = torch_graph(
        module, plant.state_shape, plant.n_inputs, residual=residual, layout=layout, input_order=input_order
    )
    try:
        config = OnnxSurrogateConfig.model_validate(
            {
                "residual": residual,
                "input_order": input_order,
                **({"state_input": "x", "control_input": "u"} if layout == "two-input" else {}),
                **options,
            }
        )
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(map(str, error["loc"]))
        raise ConfigError(f"from_torch: {where}: {error['msg']}") from None
    surrogate = OnnxSurrogate(
        config,
        graph=read.graph,
        source=read.source,
        reference=read.reference,
        # a float32 module (torch's default) computes in float32; the reading is float64
        reference_rtol=CHECK_RTOL if read.float64 else CHECK_RTOL_FLOAT32,
    )
    surrogate.bind(plant)
    return surrogate
