"""Networks trained elsewhere: a torch module (`from_torch`) or its ONNX file (surrogate `onnx`) predicts
what the module computes, runs in every embedding, has exact structured derivatives, and what cannot be
read is refused in one line naming the part."""

import re
import warnings

import numpy as np
import pytest
from conftest import needs, random_horizon_point
from test_embeddings import assert_derivatives_match

from surrogate_nmpc import build
from surrogate_nmpc.errors import ConfigError, ModelFileError, UnsupportedNetworkError
from surrogate_nmpc.networks.activations import NAMES
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
from surrogate_nmpc.testing import SHORT_HORIZON

pytestmark = needs("torch", "onnx")


@pytest.fixture(autouse=True)
def untrained_networks_bind(monkeypatch):
    """Most networks here are untrained (what is tested is their reading): the bind's check against the
    plant (`plant_tolerance`) is raised out of the way, except where a test sets it itself."""
    from surrogate_nmpc.surrogates.imported import OnnxSurrogateConfig

    monkeypatch.setattr(OnnxSurrogateConfig.model_fields["plant_tolerance"], "default", 1e9)
    OnnxSurrogateConfig.model_rebuild(force=True)
    yield
    monkeypatch.undo()
    OnnxSurrogateConfig.model_rebuild(force=True)


PLANT = IsothermalPFRPlant()
N_FIELDS, N_NODES = PLANT.state_shape
N_X, N_U = N_FIELDS * N_NODES, PLANT.n_inputs
#: what every closed loop here runs: efe on both external-function backends, both explicit-constraint
#: spaces, and single shooting
COMBINATIONS = [
    ("efe", "casadi-ipopt", "direct"),
    ("efe", "pyomo-cyipopt", "direct"),
    ("ece-fs", "pyomo-cyipopt", "direct"),
    ("ece-rs", "pyomo-cyipopt", "direct"),
    ("efe", "scipy-slsqp", "shooting"),
]


def plant_data(n=300, seed=0):
    """(x, u, x_next) of the plant's own backward-Euler step at random points of its box."""
    rng = np.random.default_rng(seed)
    lo, hi = PLANT.state_bounds()
    u_lo, u_hi = PLANT.input_bounds()
    x = rng.uniform(lo, hi, (n, *PLANT.state_shape))
    u = rng.uniform(u_lo, u_hi, (n, N_U))
    return x, u, np.stack([PLANT.predict_step(xi, ui) for xi, ui in zip(x, u)])


def fit(module, inputs, target, steps=150):
    """A few Adam steps on the mean squared error: seconds, enough for a closed loop that tracks."""
    import torch

    torch.manual_seed(0)
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-2)
    for _ in range(steps):
        optimizer.zero_grad()
        loss = ((module(*inputs) - target) ** 2).mean()
        loss.backward()
        optimizer.step()
    return module.requires_grad_(False)


def mlp(activation: str):
    """A user's MLP on [x flat, u] -> x_next: z-score normalization inside, unequal widths 24 and 16."""
    import torch

    x, u, x_next = plant_data()
    v = torch.tensor(np.concatenate([x.reshape(len(x), -1), u], axis=1))
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[activation]

    class UserMLP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", v.mean(0))
            self.register_buffer("std", v.std(0) + 1e-3)
            self.body = torch.nn.Sequential(
                torch.nn.Linear(N_X + N_U, 24),
                act(),
                torch.nn.Linear(24, 16),
                act(),
                torch.nn.Linear(16, N_X),
            )

        def forward(self, v):
            return self.body((v - self.mean) / self.std)

    torch.manual_seed(0)
    return fit(UserMLP().double(), (v,), torch.tensor(x_next.reshape(len(x), -1)))


def conv_net(inputs: str):
    """A Conv1d network in the two-input layout, padding keeping the length, SiLU and tanh. The inputs enter
    the first convolution's channels broadcast over the nodes (`expand`, as the picnn does), or through
    a linear map added to the convolution ("inject"), or are joined to the flattened convolutions
    before the output layer ("concat", a skip connection from the network input)."""
    import torch

    x, u, x_next = plant_data()

    class UserCNN(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = torch.nn.Conv1d(N_FIELDS + (N_U if inputs == "broadcast" else 0), 4, 3, padding=1)
            self.inject = torch.nn.Linear(N_U, 4 * N_NODES) if inputs == "inject" else None
            self.conv2 = torch.nn.Conv1d(4, 3, 3)
            self.out = torch.nn.Linear(3 * (N_NODES - 2) + (N_U if inputs == "concat" else 0), N_X)

        def forward(self, x, u):
            if inputs == "broadcast":
                h = self.conv1(torch.cat([x, u[:, :, None].expand(-1, -1, N_NODES)], dim=1))
            elif inputs == "inject":
                h = self.conv1(x) + self.inject(u).reshape(-1, 4, N_NODES)
            else:
                h = self.conv1(x)
            h = torch.tanh(self.conv2(torch.nn.functional.silu(h))).flatten(1)
            if inputs == "concat":
                h = torch.cat([h, u], dim=1)
            return self.out(h).reshape(-1, N_FIELDS, N_NODES)

    torch.manual_seed(0)
    return fit(UserCNN().double(), (torch.tensor(x), torch.tensor(u)), torch.tensor(x_next))


@pytest.fixture(scope="module", params=["tanh", "relu"])
def user_mlp(request):
    return request.param, mlp(request.param)


@pytest.fixture(scope="module", params=["broadcast", "inject", "concat"])
def user_cnn(request):
    return conv_net(request.param)


def module_output(module, x, u, layout="flat"):
    import torch

    x, u = torch.tensor(x), torch.tensor(u)
    with torch.no_grad():
        out = module(torch.cat([x.flatten(1), u], 1)) if layout == "flat" else module(x, u)
    return out.numpy().reshape(x.shape)


def export(module, path, layout="flat", dtype=None, dynamic=True):
    """The module as an ONNX file, the way a user writes one (the TorchScript exporter); `dynamic`: the
    batch size left free (dynamic_axes), else fixed at the example's 1 (torch's default)."""
    import torch

    if dtype is not None:
        module = module.to(dtype)
    dtype = next(module.parameters()).dtype
    args = (
        (torch.zeros(1, N_X + N_U, dtype=dtype),)
        if layout == "flat"
        else (torch.zeros(1, N_FIELDS, N_NODES, dtype=dtype), torch.zeros(1, N_U, dtype=dtype))
    )
    names = ["v"] if layout == "flat" else ["state", "control"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            dynamo=False,
            input_names=names,
            dynamic_axes={n: {0: "batch"} for n in names} if dynamic else None,
        )
    return path


def onnx_surrogate(path, **options):
    from surrogate_nmpc.surrogates.imported import OnnxSurrogate

    surrogate = OnnxSurrogate(OnnxSurrogate.Config(model=str(path), **options))
    surrogate.bind(PLANT)
    return surrogate


def test_a_module_and_its_onnx_file_predict_what_the_module_computes(user_mlp, tmp_path):
    from surrogate_nmpc import from_torch

    activation, module = user_mlp
    x, u, _ = plant_data(20, seed=1)
    expected = module_output(module, x, u)
    from_module = from_torch(module, PLANT)
    from_file = onnx_surrogate(export(module, tmp_path / "user.onnx"))
    for surrogate in (from_module, from_file):
        np.testing.assert_allclose(surrogate.predict(x, u), expected, rtol=0, atol=1e-12)
        layers = surrogate.description().layers
        assert [layer.weight.shape for layer in layers] == [(24, N_X + N_U), (16, 24), (N_X, 16)]
        assert [layer.activation and layer.activation.name for layer in layers] == [
            activation,
            activation,
            None,
        ]
    assert from_file.bound_model()["onnx_sha256"]


def test_from_torch_takes_a_plant_class_or_name_for_its_defaults_and_refuses_anything_else():
    from surrogate_nmpc import from_torch

    module = mlp("tanh")
    x, u, _ = plant_data(5, seed=2)
    expected = from_torch(module, PLANT).predict(x, u)
    for plant in (IsothermalPFRPlant, "b1"):
        np.testing.assert_allclose(from_torch(module, plant).predict(x, u), expected, rtol=0, atol=1e-12)
    with pytest.raises(
        ConfigError,
        match=r"^from_torch: plant must be a Plant instance, a Plant class or a plant's name such as 'b1', got int$",
    ):
        from_torch(module, 3)


def test_a_float32_file_is_read_in_float64_and_checked_against_onnx_runtime(user_mlp, tmp_path):
    import copy

    import torch

    _, module = user_mlp
    single = copy.deepcopy(module).to(torch.float32)
    surrogate = onnx_surrogate(export(single, tmp_path / "single.onnx"))
    x, u, _ = plant_data(20, seed=1)
    expected = module_output(single.double(), x, u)  # the float32 weights, evaluated in float64
    np.testing.assert_allclose(surrogate.predict(x, u), expected, rtol=0, atol=1e-12)


def test_a_float32_module_is_read_in_float64_and_checked_to_float32_precision(user_mlp):
    """torch's default dtype: from_torch compares with the module in float32, not to 1e-9."""
    import copy

    import torch

    from surrogate_nmpc import from_torch

    _, module = user_mlp
    single = copy.deepcopy(module).to(torch.float32)
    surrogate = from_torch(single, PLANT)
    x, u, _ = plant_data(20, seed=1)
    np.testing.assert_allclose(
        surrogate.predict(x, u), module_output(copy.deepcopy(single).double(), x, u), rtol=0, atol=1e-12
    )


def run_everywhere(surrogates: dict, tmp_path, combinations=COMBINATIONS, steps=3):
    """3-step closed loops of each surrogate on each combination: none with a failed solve, and the same
    applied inputs everywhere (the same NLP, or for single shooting the same optimum, solved to the
    solvers' tolerances)."""
    from conftest import read_jsonl

    moves = {}
    for label, surrogate in surrogates.items():
        for embedding, backend, transcriber in combinations:
            config = {
                "plant": {"name": "b1", "options": SHORT_HORIZON},
                "embedding": embedding,
                "backend": backend,
                "transcriber": transcriber,
                "steps": steps,
            }
            out = tmp_path / f"{label}-{embedding}-{backend}"
            summary = build(config, surrogate=surrogate).run(out)
            assert summary["completed"] and summary["n_failed"] == 0, (label, embedding, summary["failure"])
            moves[label, embedding, backend] = np.array(
                [step["u"] for step in read_jsonl(out / "steps.jsonl")]
            )
    u_lo, u_hi = PLANT.input_bounds()
    reference = next(iter(moves.values()))
    for run, applied in moves.items():
        np.testing.assert_allclose(
            applied, reference, rtol=0, atol=1e-3 * (u_hi - u_lo).max(), err_msg=str(run)
        )
    return moves


def test_every_embedding_runs_a_closed_loop_on_a_user_network(user_mlp, tmp_path):
    """The module through from_torch and its ONNX file, in every embedding."""
    from surrogate_nmpc import from_torch

    _, module = user_mlp
    from_module = from_torch(module, PLANT)
    from_file = onnx_surrogate(export(module, tmp_path / "user.onnx"))
    run_everywhere({"module": from_module, "file": from_file}, tmp_path)
    assert from_module.bound_model()["source"] == "torch module UserMLP"


@pytest.mark.parametrize("activation", NAMES)
def test_the_structured_derivatives_are_exact_for_every_activation(activation):
    """An untrained module of each activation (leaky_relu, elu and hardtanh with parameters other than
    the defaults), read from torch's export of it."""
    import torch

    from surrogate_nmpc import from_torch

    act = {
        "tanh": torch.nn.Tanh(),
        "sigmoid": torch.nn.Sigmoid(),
        "softplus": torch.nn.Softplus(),
        "relu": torch.nn.ReLU(),
        "leaky_relu": torch.nn.LeakyReLU(0.2),
        "elu": torch.nn.ELU(0.7),
        "silu": torch.nn.SiLU(),
        "selu": torch.nn.SELU(),
        "gelu": torch.nn.GELU(),
        "gelu_tanh": torch.nn.GELU(approximate="tanh"),
        "mish": torch.nn.Mish(),
        "hardtanh": torch.nn.Hardtanh(-0.5, 2.0),
    }[activation]
    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Linear(N_X + N_U, 12), act, torch.nn.Linear(12, N_X)).double()
    surrogate = from_torch(module, PLANT)
    assert surrogate.description().layers[0].activation.name == activation
    assert_derivatives_match(PLANT, surrogate)


def test_the_structured_derivatives_of_a_user_network_are_exact(user_mlp):
    from surrogate_nmpc import from_torch

    _, module = user_mlp
    assert_derivatives_match(PLANT, from_torch(module, PLANT))


def test_a_residual_network_adds_the_state(user_mlp):
    """residual=True: x_{k+1} = x_k + module(x_k, u_k), in predict and in the derivatives; on a module
    that gives x_{k+1} itself, the plant check at bind catches the state counted twice and says so."""
    from surrogate_nmpc import from_torch

    _, module = user_mlp
    with pytest.raises(
        UnsupportedNetworkError, match=r"with residual = false it is C 0\.0\d+: set that option"
    ):
        from_torch(module, PLANT, residual=True, plant_tolerance=0.1)  # trained on x_{k+1}: x_k added twice
    surrogate = from_torch(module, PLANT, residual=True, plant_tolerance=100.0)
    x, u, _ = plant_data(10, seed=2)
    np.testing.assert_allclose(surrogate.predict(x, u), x + module_output(module, x, u), rtol=0, atol=1e-12)
    assert_derivatives_match(PLANT, surrogate)


def test_a_conv1d_network_in_the_two_input_layout(user_cnn, tmp_path):
    from surrogate_nmpc import from_torch

    x, u, _ = plant_data(20, seed=1)
    expected = module_output(user_cnn, x, u, layout="two-input")
    from_module = from_torch(user_cnn, PLANT, layout="two-input")
    path = export(user_cnn, tmp_path / "cnn.onnx", layout="two-input")
    with warnings.catch_warnings():  # ONNX Runtime has no float64 Conv: ONNX's reference evaluator checks it
        warnings.simplefilter("error")
        from_file = onnx_surrogate(path, state_input="state", control_input="control")
    for surrogate in (from_module, from_file):
        np.testing.assert_allclose(surrogate.predict(x, u), expected, rtol=0, atol=1e-12)
    assert_derivatives_match(PLANT, from_module)
    run_everywhere({"module": from_module}, tmp_path)


def test_batch_normalization_in_eval_mode_is_read_as_the_affine_map_it_is():
    import torch

    from surrogate_nmpc import from_torch

    torch.manual_seed(1)
    norm = torch.nn.BatchNorm1d(16)
    module = torch.nn.Sequential(
        torch.nn.Linear(N_X + N_U, 16), norm, torch.nn.Tanh(), torch.nn.Linear(16, N_X)
    )
    module = module.double().requires_grad_(False)
    norm.running_mean.normal_()
    norm.running_var.uniform_(0.5, 2.0)
    norm.weight.normal_()
    norm.bias.normal_()
    x, u, _ = plant_data(10, seed=5)
    with pytest.raises(
        UnsupportedNetworkError, match=r"in training mode, where its batch normalization '1'.*module.eval\(\)"
    ):
        from_torch(module, PLANT)  # a fresh module is in training mode: batch statistics, another function
    assert module.training
    surrogate = from_torch(module.eval(), PLANT)
    np.testing.assert_allclose(surrogate.predict(x, u), module_output(module, x, u), rtol=0, atol=1e-12)
    assert len(surrogate.description().layers) == 2  # folded into the first layer


# ---- what cannot be read --------------------------------------------------------------------------
def one_line(exc_info) -> str:
    message = str(exc_info.value)
    assert "\n" not in message
    return message


def test_an_unsupported_operator_is_named_with_the_supported_list():
    import torch

    module = torch.nn.Sequential(
        torch.nn.Linear(N_X + N_U, 8), torch.nn.Softsign(), torch.nn.Linear(8, N_X)
    ).double()
    from surrogate_nmpc import from_torch

    with pytest.raises(UnsupportedNetworkError) as exc_info:
        from_torch(module, PLANT)
    message = one_line(exc_info)
    assert "node '/1/Abs' (Abs) is not supported" in message  # Softsign: x / (1 + abs(x))
    assert "supported operators: Gemm, MatMul" in message and "Tanh, " in message and "Gelu" in message


def test_a_skip_connection_from_the_network_input_is_read():
    """The input joined again after a hidden layer: the last layer takes it through its input weight."""
    import torch

    from surrogate_nmpc import from_torch

    class InputSkip(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = torch.nn.Linear(N_X + N_U, 8), torch.nn.Linear(8 + N_X + N_U, N_X)

        def forward(self, v):
            return self.b(torch.cat([torch.tanh(self.a(v)), v], 1))

    torch.manual_seed(0)
    module = InputSkip().double()
    surrogate = from_torch(module, PLANT)
    x, u, _ = plant_data(10, seed=6)
    np.testing.assert_allclose(surrogate.predict(x, u), module_output(module, x, u), rtol=0, atol=1e-12)
    assert [layer.input_weight is not None for layer in surrogate.description().layers] == [False, True]
    assert_derivatives_match(PLANT, surrogate)


def test_a_skip_between_hidden_layers_is_refused():
    import torch

    from surrogate_nmpc import from_torch

    class HiddenSkip(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = torch.nn.Linear(N_X + N_U, 8), torch.nn.Linear(8, 8)
            self.c = torch.nn.Linear(16, N_X)

        def forward(self, v):
            h1 = torch.tanh(self.a(v))
            return self.c(torch.cat([torch.tanh(self.b(h1)), h1], 1))

    with pytest.raises(UnsupportedNetworkError) as exc_info:
        from_torch(HiddenSkip().double(), PLANT)
    assert "takes the output of layer 1 where layer 2 came after it" in one_line(exc_info)


def test_modules_that_do_not_fit_the_plant_or_the_reader_are_refused():
    import torch

    from surrogate_nmpc import from_torch

    with pytest.raises(UnsupportedNetworkError, match="takes a torch.nn.Module, got str"):
        from_torch("net.onnx", PLANT)
    wrong_outputs = torch.nn.Linear(N_X + N_U, N_X + 1).double()
    with pytest.raises(UnsupportedNetworkError) as exc_info:
        from_torch(wrong_outputs, PLANT)
    assert f"the output has {N_X + 1} values per batch row; plant 'b1' has {N_X} states" in one_line(exc_info)
    with pytest.raises(UnsupportedNetworkError) as exc_info:
        from_torch(torch.nn.Linear(N_X + N_U + 1, N_X).double(), PLANT)
    assert "cannot trace Linear" in one_line(exc_info)

    class Branching(torch.nn.Module):  # data-dependent control flow: the trace is not the module
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Linear(N_X + N_U, N_X)

        def forward(self, v):
            return self.a(v) if float(v.sum()) > 0 else -self.a(v)

    with pytest.raises(UnsupportedNetworkError) as exc_info:
        from_torch(Branching().double(), PLANT)
    assert "differs from the torch module" in one_line(exc_info)


def test_bad_onnx_surrogate_options_and_files(tmp_path, user_mlp):
    from surrogate_nmpc.surrogates.imported import OnnxSurrogate

    with pytest.raises(ModelFileError, match="needs option `model`"):
        OnnxSurrogate().bind(PLANT)
    with pytest.raises(ModelFileError, match="does not exist"):
        onnx_surrogate(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a protobuf at all")
    with pytest.raises(ModelFileError, match="is not an ONNX model"):
        onnx_surrogate(tmp_path / "junk.onnx")
    path = export(user_mlp[1], tmp_path / "user.onnx")
    with pytest.raises(UnsupportedNetworkError, match="the two-input layout needs exactly 'x' and 'u'"):
        onnx_surrogate(path, state_input="x", control_input="u")
    with pytest.raises(ConfigError, match="give both state_input and control_input"):
        build(
            {
                "plant": "b1",
                "embedding": "efe",
                "surrogate": {"name": "onnx", "options": {"state_input": "x"}},
            }
        )


def test_build_takes_a_surrogate_instance_only_where_it_fits(user_mlp):
    from surrogate_nmpc import from_torch

    surrogate = from_torch(user_mlp[1], PLANT)
    with pytest.raises(ConfigError, match="surrogate: expected a Surrogate instance, got IsothermalPFRPlant"):
        build({"plant": "b1", "embedding": "efe"}, surrogate=PLANT)
    loop = build({"plant": "b1", "embedding": "efe"}, surrogate=surrogate)
    assert loop.experiment.surrogate is surrogate


@needs("onnxruntime")
def test_check_plugin_passes_on_an_onnx_file(user_mlp, tmp_path, capsys):
    from surrogate_nmpc.cli import main

    path = export(user_mlp[1], tmp_path / "user.onnx")
    options = ["--option", f"model={path}", "--option", "plant_tolerance=0.1"]
    assert main(["check-plugin", "onnx", "--plant", "b1", *options]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(line.startswith("PASS ") for line in lines), lines
    binds = next(line for line in lines if line.startswith("PASS binds to b1"))
    assert re.search(r"one-step error against the plant \(RMS of each field's range\) C 0\.0\d", binds), binds
    assert "reading against ONNX Runtime" in binds


def test_the_reader_agrees_with_onnx_runtime_on_a_hand_written_graph(tmp_path):
    """Nodes torch does not write for these modules (MatMul, Div, Sub from a constant, Transpose,
    Squeeze, a 2-D convolution of height 1, LeakyRelu and Elu with their alpha, Gemm's alpha and beta),
    in float32 (ONNX Runtime has no float64 Conv), compared with ONNX Runtime by the bind and here."""
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(3)
    init = lambda name, *shape: numpy_helper.from_array(  # noqa: E731
        (rng.normal(size=shape) * 0.3).astype(np.float32), name
    )
    k = 3
    nodes = [
        helper.make_node(
            "Constant", [], ["two"], value=numpy_helper.from_array(np.array(2.0, dtype=np.float32), "two")
        ),
        helper.make_node("Div", ["v", "two"], ["half"]),
        helper.make_node("Sub", ["offset", "half"], ["centred"]),  # constant - value
        helper.make_node("MatMul", ["centred", "W0"], ["h0"]),  # (B, 4 * N_NODES)
        helper.make_node("Reshape", ["h0", "shape4"], ["h0r"]),  # (B, 4, 1, N_NODES)
        helper.make_node("LeakyRelu", ["h0r"], ["a0"], alpha=0.2),
        helper.make_node("Conv", ["a0", "K", "kb"], ["c"], pads=[0, 1, 0, 1], kernel_shape=[1, k]),
        helper.make_node("Squeeze", ["c", "axis2"], ["cs"]),  # (B, 2, N_NODES)
        helper.make_node("Transpose", ["cs"], ["ct"], perm=[0, 2, 1]),
        helper.make_node("Elu", ["ct"], ["a1"], alpha=0.5),
        helper.make_node("Flatten", ["a1"], ["f"], axis=1),
        helper.make_node("Gemm", ["f", "W1", "b1"], ["y"], transB=1, alpha=0.5, beta=2.0),
    ]
    graph = helper.make_graph(
        nodes,
        "hand",
        [helper.make_tensor_value_info("v", TensorProto.FLOAT, ["batch", N_X + N_U])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", N_X])],
        [
            init("offset", N_X + N_U),
            init("W0", N_X + N_U, 4 * N_NODES),
            numpy_helper.from_array(np.array([-1, 4, 1, N_NODES]), "shape4"),
            init("K", 2, 4, 1, k),
            init("kb", 2),
            numpy_helper.from_array(np.array([2]), "axis2"),
            init("W1", N_X, 2 * N_NODES),
            init("b1", N_X),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path = tmp_path / "hand.onnx"
    path.write_bytes(model.SerializeToString())
    surrogate = onnx_surrogate(path)  # the bind compares the reading with ONNX Runtime
    assert [str(layer.activation) for layer in surrogate.description().layers] == [
        "leaky_relu(alpha=0.2)",
        "elu(alpha=0.5)",
        "None",
    ]
    import onnxruntime

    x, u, _ = plant_data(5, seed=4)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = session.run(None, {"v": np.concatenate([x.reshape(5, -1), u], axis=1).astype(np.float32)})
    np.testing.assert_allclose(surrogate.predict(x, u), out.reshape(x.shape), rtol=1e-5, atol=1e-5)


def test_export_refuses_a_network_with_a_skip_connection(user_mlp, tmp_path):
    """OMLT's reader takes a Gemm/activation chain: a residual output cannot be written as one."""
    from surrogate_nmpc import from_torch
    from surrogate_nmpc.errors import UnsupportedModelError
    from surrogate_nmpc.networks.onnx_writer import export_onnx

    surrogate = from_torch(user_mlp[1], PLANT, residual=True, plant_tolerance=100.0)
    with pytest.raises(UnsupportedModelError, match="skip connection from its input"):
        export_onnx(surrogate.description(), tmp_path / "out.onnx")
    assert not (tmp_path / "out.onnx").exists()


def test_files_with_a_fixed_batch_size_and_computed_shapes_are_read(user_mlp, tmp_path):
    """torch's default export fixes the batch at the example's size; a view(h.size(0), -1) writes Shape
    and Gather nodes: both read, and the first is still checked against ONNX Runtime point by point."""
    import torch

    _, module = user_mlp
    x, u, _ = plant_data(10, seed=7)
    fixed = onnx_surrogate(export(module, tmp_path / "fixed.onnx", dynamic=False))
    np.testing.assert_allclose(fixed.predict(x, u), module_output(module, x, u), rtol=0, atol=1e-12)

    class Viewed(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = torch.nn.Linear(N_X + N_U, 8), torch.nn.Linear(8, N_X)

        def forward(self, v):
            h = torch.tanh(self.a(v)).reshape(v.size(0), 2, 4)
            return self.b(h.view(h.size(0), -1))

    viewed = Viewed().double()
    surrogate = onnx_surrogate(export(viewed, tmp_path / "viewed.onnx"))
    np.testing.assert_allclose(surrogate.predict(x, u), module_output(viewed, x, u), rtol=0, atol=1e-12)


def test_slices_and_activations_of_activations_are_read():
    """v[:, :n_x] + net(v) (a residual written inside the module: a Slice and a skip from the input), and
    SiLU of a tanh output (the Sigmoid/Mul pattern on an activation's output)."""
    import torch

    from surrogate_nmpc import from_torch

    class Inside(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = torch.nn.Linear(N_X + N_U, 8), torch.nn.Linear(8, N_X)

        def forward(self, v):
            return v[:, :N_X] + self.b(torch.nn.functional.silu(torch.tanh(self.a(v))))

    torch.manual_seed(0)
    module = Inside().double()
    surrogate = from_torch(module, PLANT)
    x, u, _ = plant_data(10, seed=8)
    np.testing.assert_allclose(surrogate.predict(x, u), module_output(module, x, u), rtol=0, atol=1e-12)
    assert [str(layer.activation) for layer in surrogate.description().layers] == ["tanh", "silu", "None"]


def test_a_two_input_module_read_as_flat_and_a_tall_2d_convolution_are_refused(user_cnn):
    import torch

    from surrogate_nmpc import from_torch

    with pytest.raises(UnsupportedNetworkError, match="layout='two-input'"):
        from_torch(user_cnn, PLANT)

    class Tall(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.c = torch.nn.Conv2d(1, 2, (1, 3))
            self.out = torch.nn.Linear(2 * 2 * ((N_X + N_U) // 2 - 2), N_X)  # 2 channels x 2 rows x 4

        def forward(self, v):
            h = torch.tanh(self.c(v.reshape(-1, 1, 2, (N_X + N_U) // 2)))
            return self.out(h.flatten(1))

    with pytest.raises(UnsupportedNetworkError) as exc_info:
        from_torch(Tall().double(), PLANT)
    assert "a 2-D convolution is read on inputs of height 1, not 2" in one_line(exc_info)


def test_a_swish_with_another_alpha_is_refused():
    from onnx import TensorProto, helper

    from surrogate_nmpc.networks.onnx_reader import describe_onnx

    graph = helper.make_graph(
        [helper.make_node("Swish", ["v"], ["h"], alpha=2.0), helper.make_node("Identity", ["h"], ["y"])],
        "swish",
        [helper.make_tensor_value_info("v", TensorProto.DOUBLE, ["batch", N_X + N_U])],
        [helper.make_tensor_value_info("y", TensorProto.DOUBLE, ["batch", N_X])],
    )
    with pytest.raises(UnsupportedNetworkError, match="Swish with alpha = 2"):
        describe_onnx(helper.make_model(graph), PLANT)


def test_a_user_network_runs_on_one_torch_thread_unless_told_otherwise(user_mlp, tmp_path):
    """The `onnx` surrogate and `from_torch` share the built-in surrogates' default: one thread, set when
    the closed loop is assembled; `torch_threads` changes it."""
    import torch

    from surrogate_nmpc import from_torch

    _, module = user_mlp
    config = {"plant": {"name": "b1", "options": SHORT_HORIZON}, "embedding": "efe", "steps": 1}
    torch.set_num_threads(2)
    build(config, surrogate=from_torch(module, PLANT))
    assert torch.get_num_threads() == 1
    path = export(module, tmp_path / "user.onnx")
    build({**config, "surrogate": {"name": "onnx", "options": {"model": str(path), "torch_threads": 2}}})
    assert torch.get_num_threads() == 2
    build({**config, "surrogate": {"name": "onnx", "options": {"model": str(path)}}})
    assert torch.get_num_threads() == 1


class SlicingNet:
    """A user's network that takes x and u apart with every kind of slice torch writes (an open end,
    a negative start, a step) and chains the activations people use between its layers."""

    @staticmethod
    def make(beta_softplus: bool):
        import torch

        class Net(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.inp = torch.nn.Linear(N_X + N_U, 16)
                self.hidden = torch.nn.ModuleList(torch.nn.Linear(16, 16) for _ in range(4))
                self.acts = torch.nn.ModuleList(
                    [
                        torch.nn.GELU(),
                        torch.nn.Mish(),
                        torch.nn.SELU(),
                        torch.nn.GELU(approximate="tanh"),
                        torch.nn.Softplus(beta=2.0) if beta_softplus else torch.nn.Hardtanh(-0.5, 2.0),
                    ]
                )
                self.out = torch.nn.Linear(16, N_X)
                self.u_gain = torch.nn.Linear(N_U, N_X)

            def forward(self, v):
                x, u, last = v[:, :N_X], v[:, N_X:], v[:, -N_U:]  # u: an open end (INT64_MAX)
                h = self.acts[0](self.inp(torch.cat([x, u], dim=1)))
                for layer, act in zip(self.hidden, self.acts[1:]):
                    h = act(layer(h))
                every_other = x[:, ::2].repeat_interleave(2, dim=1)  # a slice with a step
                return x + 0.1 * self.out(h) + 0.01 * self.u_gain(last) + 0 * every_other

        torch.manual_seed(3)
        return Net().double().eval()


@pytest.mark.filterwarnings("ignore:surrogate 'onnx' from .*nothing here runs the graph")
@pytest.mark.parametrize("dynamo", [False, True], ids=["torchscript", "default-exporter"])
def test_both_exporters_files_with_open_slices_and_every_smooth_activation_are_read(dynamo, tmp_path):
    """torch.onnx.export as users call it: the default (dynamo) exporter writes its weights to a
    `.onnx.data` file beside the model, both write open slice ends as INT64_MAX; what is read predicts
    what the module computes (and agrees with ONNX Runtime at bind)."""
    import contextlib
    import io

    import torch

    # the default exporter's Softplus(beta) adds a threshold switch (Where), which is not read; ONNX
    # Runtime has no float64 Selu, so that file's agreement check is skipped with a warning (filtered)
    module = SlicingNet.make(beta_softplus=not dynamo)
    path = tmp_path / "user.onnx"
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (torch.zeros(2, N_X + N_U, dtype=torch.float64),), str(path), dynamo=dynamo)
    assert (tmp_path / "user.onnx.data").exists() == dynamo
    surrogate = onnx_surrogate(path)
    names = [str(layer.activation) for layer in surrogate.description().layers]
    last = "softplus" if not dynamo else "hardtanh(min=-0.5, max=2)"
    assert names == ["gelu", "mish", "selu", "gelu_tanh", last, "None"]
    x, u, _ = plant_data(20, seed=4)
    # the default exporter stores the module's Python scalars (0.1, 0.01) as float32 constants
    atol = 1e-8 if dynamo else 1e-12
    np.testing.assert_allclose(surrogate.predict(x, u), module_output(module, x, u), rtol=0, atol=atol)
    assert_derivatives_match(PLANT, surrogate)


def test_a_network_trained_on_u_then_x_is_refused_with_the_order_that_fits_and_binds_with_it(tmp_path):
    """A flat network whose input is [u | x] reads cleanly as [x | u] and would drive the loop to the
    wrong place: the plant check at bind refuses it and names `input_order`; with it the network binds,
    from the module and from its file, and predicts what the module computes."""
    import torch

    from surrogate_nmpc import from_torch

    x, u, x_next = plant_data()
    v = torch.tensor(np.concatenate([u, x.reshape(len(x), -1)], axis=1))  # u first
    torch.manual_seed(0)
    body = torch.nn.Sequential(
        torch.nn.Linear(N_X + N_U, 24), torch.nn.Tanh(), torch.nn.Linear(24, N_X)
    ).double()
    module = fit(body, (v,), torch.tensor(x_next.reshape(len(x), -1)), steps=300)
    with pytest.raises(UnsupportedNetworkError) as refused:
        from_torch(module, PLANT, plant_tolerance=0.1)
    assert re.search(r"off the plant's own step by C 0\.[1-9]\d* of each field's range", one_line(refused))
    assert re.search(r'with input_order = \["u", "x"\] it is C 0\.0\d+: set that option', one_line(refused))
    from_module = from_torch(module, PLANT, input_order=["u", "x"], plant_tolerance=0.1)
    path = export(module, tmp_path / "u-first.onnx")
    from_file = onnx_surrogate(path, input_order=["u", "x"], plant_tolerance=0.1)
    xs, us, _ = plant_data(10, seed=3)
    with torch.no_grad():
        expected = module(torch.tensor(np.concatenate([us, xs.reshape(10, -1)], axis=1))).numpy()
    for surrogate in (from_module, from_file):
        np.testing.assert_allclose(surrogate.predict(xs, us).reshape(10, -1), expected, rtol=0, atol=1e-12)
        record = surrogate.bind_record()
        assert record["plant"]["rms_of_range"]["C"] < 0.1 and record["plant"]["points"] == 32
        assert record["reading"]["largest_gap_of_range"] < 1e-9
    u_first = [
        *range(N_X, N_X + N_U),
        *range(N_X),
    ]  # the same as a permutation: entry j holds value u_first[j]
    np.testing.assert_allclose(
        onnx_surrogate(path, input_order=u_first).predict(xs, us),
        from_file.predict(xs, us),
        rtol=0,
        atol=1e-12,
    )
    with pytest.raises(
        UnsupportedNetworkError, match=r"input_order must be \['x', 'u'\], \['u', 'x'\] or a permutation"
    ):
        onnx_surrogate(path, input_order=[0, 0, *range(2, N_X + N_U)])


def test_a_users_network_exports_in_both_forms_and_the_plant_units_file_gives_the_same_closed_loop(
    user_mlp, tmp_path, capsys
):
    """`export --surrogate onnx`: a user's network to the Gemm/activation chain OMLT reads, and to one
    graph in plant units that the `onnx` surrogate reads back as the same network and that runs the same
    closed loop; read as a residual network (a skip connection from its input), only the second form
    holds it, and the first is refused saying so."""
    from omlt.io import load_onnx_neural_network_with_bounds

    from surrogate_nmpc.cli import main

    _, module = user_mlp
    source = export(module, tmp_path / "user.onnx")
    omlt_file, units_file = tmp_path / "omlt.onnx", tmp_path / "units.onnx"
    common = ["export", "b1", "--surrogate", "onnx", "--model", str(source)]
    assert main([*common, "--onnx", str(omlt_file)]) == 0
    layers = list(load_onnx_neural_network_with_bounds(str(omlt_file)).layers)[1:]
    assert [layer.activation for layer in layers][-1] == "linear" and len(layers) == 3
    assert main([*common, "--form", "plant-units", "--onnx", str(units_file)]) == 0
    original, back = onnx_surrogate(source), onnx_surrogate(units_file)
    x, u, _ = plant_data(20, seed=6)
    np.testing.assert_allclose(back.predict(x, u), original.predict(x, u), rtol=0, atol=1e-12)
    run_everywhere({"original": original, "exported": back}, tmp_path, combinations=COMBINATIONS[:1], steps=2)
    # a residual network has a skip connection from its input: no Gemm chain holds it, the plant-units graph does
    residual = ["export", "b1", "--surrogate", "onnx", "--model", str(source), "--option", "residual=true"]
    capsys.readouterr()
    assert main([*residual, "--onnx", str(tmp_path / "r-omlt.onnx")]) == 2
    assert "skip connection from its input" in capsys.readouterr().err
    assert main([*residual, "--form", "plant-units", "--onnx", str(tmp_path / "r.onnx")]) == 0
    np.testing.assert_allclose(
        onnx_surrogate(tmp_path / "r.onnx").predict(x, u),
        onnx_surrogate(source, residual=True).predict(x, u),
        rtol=0,
        atol=1e-12,
    )


@pytest.mark.parametrize("user_mlp", ["tanh"], indirect=True)
def test_bench_on_a_users_network_runs_every_embedding_in_one_command(user_mlp, tmp_path, registry):
    """`surrogate-nmpc bench NETWORK.onnx --plant b1`: the mechanistic baseline, every network embedding
    on casadi-ipopt and pyomo-cyipopt and single shooting on that file; two of them run here."""
    import subprocess
    import sys

    from surrogate_nmpc.bench.matrix import expand, network_matrix

    path = export(user_mlp[1], tmp_path / "user.onnx")
    cases = expand(network_matrix(str(path), "b1", {"plant_tolerance": 0.1}), registry)
    assert {(c.approach, c.backend) for c in cases} == {
        ("direct transcription", "casadi-ipopt"),
        *((a, b) for a in ("EFE", "ECE-FS", "ECE-RS") for b in ("casadi-ipopt", "pyomo-cyipopt")),
        ("shooting", "scipy-slsqp"),
    }
    assert [c.id for c in cases if c.baseline] == ["b1-mechanistic-casadi-ipopt"]
    assert all(
        c.experiment["surrogate"]["options"] == {"plant_tolerance": 0.1, "model": str(path)}
        for c in cases[1:]
    )
    out = tmp_path / "bench"
    command = [
        sys.executable,
        "-m",
        "surrogate_nmpc.cli",
        "bench",
        str(path),
        "--plant",
        "b1",
        "--steps",
        "1",
    ]
    only = ["--only", "b1-mechanistic-*", "--only", "*-efe-casadi-ipopt-*", "--out", str(out), "--no-figures"]
    proc = subprocess.run([*command, *only], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "b1-onnx-efe-casadi-ipopt-direct" in (out / "table3.md").read_text()
    refused = subprocess.run(command[:-4], capture_output=True, text=True)
    assert refused.returncode == 2 and "name the plant the network steps with --plant" in refused.stderr


def layer_norm_mlp():
    """A user's MLP with LayerNorm before each activation (Linear -> LayerNorm -> GELU, its tanh form,
    which Pyomo can write too), trained briefly."""
    import torch

    x, u, x_next = plant_data()
    v = torch.tensor(np.concatenate([x.reshape(len(x), -1), u], axis=1))
    torch.manual_seed(0)
    module = torch.nn.Sequential(
        torch.nn.Linear(N_X + N_U, 16),
        torch.nn.LayerNorm(16),
        torch.nn.GELU(approximate="tanh"),
        torch.nn.Linear(16, 12),
        torch.nn.LayerNorm(12),
        torch.nn.GELU(approximate="tanh"),
        torch.nn.Linear(12, N_X),
    ).double()
    return fit(module, (v,), torch.tensor(x_next.reshape(len(x), -1)), steps=300).eval()


def test_a_layer_norm_network_is_read_differentiated_and_runs_in_every_embedding(tmp_path):
    """LayerNorm (ONNX LayerNormalization) normalizes a layer's values before its activation: read as the
    layer's normalization, evaluated alike in numpy, torch, CasADi and Pyomo; efe differentiates it with
    torch.func (the structured blocks take elementwise layers only); every embedding's closed loop agrees."""
    from surrogate_nmpc import from_torch
    from surrogate_nmpc.embeddings.efe import EFEEmbedding, HorizonEquations

    module = layer_norm_mlp()
    surrogate = from_torch(module, PLANT, plant_tolerance=0.1)
    layers = surrogate.description().layers
    assert [layer.norm is not None for layer in layers] == [True, True, False]
    assert [str(layer.activation) for layer in layers] == ["gelu_tanh", "gelu_tanh", "None"]
    x, u, _ = plant_data(20, seed=7)
    np.testing.assert_allclose(surrogate.predict(x, u), module_output(module, x, u), rtol=0, atol=1e-12)
    from_file = onnx_surrogate(export(module, tmp_path / "ln.onnx"), plant_tolerance=0.1)
    np.testing.assert_allclose(from_file.predict(x, u), surrogate.predict(x, u), rtol=0, atol=1e-12)

    d = EFEEmbedding().derivatives(PLANT, surrogate)
    assert not d.structured
    dense = HorizonEquations(d, 3, 2, dense=True)
    y = random_horizon_point(PLANT, 3, 2)
    rows, cols = dense.jacobian_structure()
    jac = np.zeros((dense.n_equations, dense.n_inputs))
    np.add.at(jac, (rows, cols), dense.jacobian(y))
    fd = np.stack(
        [(dense.residuals(y + 1e-6 * e) - dense.residuals(y - 1e-6 * e)) / 2e-6 for e in np.eye(len(y))],
        axis=1,
    )
    np.testing.assert_allclose(jac, fd, atol=1e-6)

    combinations = [*COMBINATIONS, ("ece-rs", "casadi-ipopt", "direct"), ("ece-fs", "casadi-ipopt", "direct")]
    run_everywhere({"layer-norm": surrogate}, tmp_path, combinations=combinations, steps=2)

    from surrogate_nmpc.errors import UnsupportedModelError
    from surrogate_nmpc.networks.onnx_writer import export_onnx, export_plant_units

    plain = export_plant_units(surrogate.description(), tmp_path / "plain.onnx", PLANT)
    np.testing.assert_allclose(
        onnx_surrogate(plain).predict(x, u), surrogate.predict(x, u), rtol=0, atol=1e-12
    )
    with pytest.raises(UnsupportedModelError, match="uses a layer normalization.*--form plant-units"):
        export_onnx(surrogate.description(), tmp_path / "omlt.onnx")
