"""ReLU-family networks people train: smoothed for Ipopt by default with a measured and bounded
difference to the exact network, derivatives that match finite differences, closed loops of every
network embedding on the full Benchmark 1 horizon that track the setpoint and agree, and the exact
kinks kept where asked (`kinks = "exact"`)."""

import numpy as np
import pytest
from conftest import needs, read_jsonl
from test_embeddings import assert_derivatives_match
from test_imported_networks import PLANT, fit, plant_data

from surrogate_nmpc import build
from surrogate_nmpc.embeddings.kinks import DEFAULT_KINK_TOLERANCE
from surrogate_nmpc.networks import smoothing
from surrogate_nmpc.networks.activations import KINKED, Activation

pytestmark = needs("torch", "onnx")


def user_relu(kind: str):
    """A user's MLP on [x flat, u] -> x_next: ReLU 12-24-24-10 or LeakyReLU(0.2) 12-32-16-10, z-scored inside."""
    import torch

    x, u, x_next = plant_data(600)
    v = torch.tensor(np.concatenate([x.reshape(len(x), -1), u], axis=1))
    y = torch.tensor(x_next.reshape(len(x), -1))
    act, widths = {
        "relu": (torch.nn.ReLU, (24, 24)),
        "leaky_relu": (lambda: torch.nn.LeakyReLU(0.2), (32, 16)),
    }[kind]
    torch.manual_seed(0)
    layers, width = [], v.shape[1]
    for w in widths:
        layers += [torch.nn.Linear(width, w), act()]
        width = w
    body = torch.nn.Sequential(*layers, torch.nn.Linear(width, y.shape[1])).double()
    mean, std, y_mean, y_std = v.mean(0), v.std(0), y.mean(0), y.std(0)

    class UserMLP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.body = body

        def forward(self, v):
            return y_mean + y_std * self.body((v - mean) / std)

    return fit(UserMLP(), (v,), y, steps=400).eval()


@pytest.fixture(scope="module", params=["relu", "leaky_relu"])
def kinked(request):
    from surrogate_nmpc import from_torch

    return request.param, from_torch(user_relu(request.param), PLANT)


@pytest.mark.parametrize("name", sorted(KINKED))
def test_a_smoothed_kink_stays_within_its_stated_gap_and_is_twice_differentiable(name):
    """|smoothed - exact| <= `smoothing_gap` everywhere (log(2)/s per positive part), the smoothed slope
    and curvature are the finite differences of its values, and its slope never exceeds `lipschitz`."""
    import torch

    exact = Activation(name, *((0.2,) if name == "leaky_relu" else (-0.5, 2.0) if name == "hardtanh" else ()))
    z = np.linspace(-4, 4, 4001)
    for s in (2.0, 20.0, 200.0):
        smooth = exact.smoothed(s)
        assert smooth.smooth and not exact.smooth
        gap = np.abs(smooth.numpy(z) - exact.numpy(z)).max()
        assert 0 < gap <= smooth.smoothing_gap * (1 + 1e-12)
        t = torch.tensor(z[1:-1])
        value, slope, curvature = (a.numpy() for a in smooth.with_derivatives(t))
        h = z[1] - z[0]
        np.testing.assert_allclose(value, smooth.numpy(z[1:-1]), rtol=0, atol=1e-13)
        np.testing.assert_allclose(
            slope, (smooth.numpy(z[2:]) - smooth.numpy(z[:-2])) / (2 * h), atol=1e-4 * s
        )
        second = (smooth.numpy(z[2:]) - 2 * smooth.numpy(z[1:-1]) + smooth.numpy(z[:-2])) / h**2
        np.testing.assert_allclose(curvature, second, atol=2e-3 * s * s)
        assert slope.max() <= smooth.lipschitz * (1 + 1e-9)
    with pytest.raises(ValueError, match="a sharpness smooths a kinked activation"):
        Activation("tanh", sharpness=10.0)


def test_the_bound_holds_and_the_sharpness_is_the_least_that_meets_the_tolerance(kinked):
    _, surrogate = kinked
    description = surrogate.description()
    assert smoothing.is_kinked(description)
    for s in (5.0, 50.0):
        measured = smoothing.smoothing_gap(description, s)
        assert (measured <= smoothing.smoothing_bound(description, s)).all() and measured.max() > 0
    chosen = smoothing.choose_sharpness(description, 1e-3)
    assert chosen.measured_gap <= 1e-3 <= chosen.bound
    ladder = smoothing.SHARPNESS_LADDER
    below = ladder[ladder.index(chosen.sharpness) - 1]
    assert smoothing.smoothing_gap(description, below).max() > 1e-3  # the one before it did not meet it


def test_the_derivatives_of_a_smoothed_network_are_exact(kinked):
    """What efe hands Ipopt by default, the smoothed network: its Jacobian and Hessian against the dense
    torch.func ones and finite differences."""
    from surrogate_nmpc.embeddings.efe import EFEEmbedding

    _, surrogate = kinked
    assert EFEEmbedding().network(surrogate).layers[0].activation.sharpness is not None
    assert_derivatives_match(PLANT, surrogate)


#: Benchmark 1 on its full horizon, the setpoint change brought forward to step 3
B1 = {"name": "b1", "options": {"setpoint_changes": [[3, 0.3]]}}
#: ece-fs on casadi-ipopt: smoothed, the ReLU family's full space needs no complementarity (the slower
#: Pyomo full space is benchmarked in benchmarks/bench_kinked_networks.py)
ROWS = [("efe", "casadi-ipopt"), ("ece-rs", "casadi-ipopt"), ("ece-fs", "casadi-ipopt")]


def test_every_network_embedding_tracks_the_setpoint_with_a_relu_network(kinked, tmp_path):
    """The full horizon, where the exact kinks hit max_iter at every step: smoothed by default, each
    embedding solves every step and the outlet moves to the new setpoint; the summary records the
    sharpness chosen, its measured difference (within the tolerance) and its bound. efe and ece-rs on
    casadi-ipopt solve one NLP and apply the same inputs; ece-fs, with a variable per neuron, starts
    Ipopt elsewhere and may settle in another local optimum of this nonconvex problem."""
    _, surrogate = kinked
    u_lo, u_hi = PLANT.input_bounds()
    applied = {}
    for embedding, backend in ROWS:
        out = tmp_path / embedding
        config = {"plant": B1, "embedding": embedding, "backend": backend, "steps": 10}
        summary = build(config, surrogate=surrogate).run(out)
        assert summary["n_failed"] == 0 and summary["failure"] is None, (embedding, summary["failure"])
        record = summary["network"]["embedding"]
        assert (
            record["kinks"] == "smooth"
            and record["measured_gap"] <= record["tolerance"] == DEFAULT_KINK_TOLERANCE
        )
        assert record["measured_gap"] <= record["bound"] and record["sharpness"] in smoothing.SHARPNESS_LADDER
        steps = read_jsonl(out / "steps.jsonl")
        applied[embedding] = np.array([s["u"] for s in steps])
        y = np.array([s["y"][0] for s in steps])
        assert abs(y[-1] - 0.3) < abs(y[3] - 0.3) / 2  # on its way to the new setpoint 0.3 from 0.4
    np.testing.assert_allclose(applied["ece-rs"], applied["efe"], rtol=0, atol=1e-4 * (u_hi - u_lo).max())


def test_exact_kinks_are_kept_where_asked_and_recorded(kinked, tmp_path):
    _, surrogate = kinked
    config = {
        "plant": {"name": "b1", "options": {"prediction_horizon": 2, "control_horizon": 1}},
        "embedding": {"name": "efe", "options": {"kinks": "exact"}},
        "steps": 1,
    }
    summary = build(config, surrogate=surrogate).run(tmp_path / "exact")
    assert summary["network"]["embedding"] == {"kinks": "exact"}
    fixed = {**config, "embedding": {"name": "efe", "options": {"kink_sharpness": 50.0}}}
    record = build(fixed, surrogate=surrogate).run(tmp_path / "fixed")["network"]["embedding"]
    assert record["sharpness"] == 50.0 and record["tolerance"] is None
