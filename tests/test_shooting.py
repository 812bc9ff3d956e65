"""Single shooting with SLSQP: exact derivatives, agreement with the solver's finite differences, closed loop."""

import numpy as np
import pytest
from conftest import needs, read_jsonl, steps_array

from surrogate_nmpc import build
from surrogate_nmpc.errors import IncompatibleCombinationError

pytestmark = needs("casadi")


def shooting_loop(derivatives="exact", steps=1, **extra):
    config = {
        "plant": "b1",
        "transcriber": {"name": "shooting", "options": {"derivatives": derivatives}},
        "steps": steps,
    }
    return build({**config, **extra})


def nlp_at_a_random_point(loop, seed=0):
    problem = loop.problem
    plant = loop.plant
    rng = np.random.default_rng(seed)
    x0 = plant.initial_state() + rng.uniform(-0.05, 0.05, plant.state_shape)
    u_prev = plant.initial_input()
    nlp = problem._nlp(x0, plant.setpoint(0), u_prev)
    v = rng.uniform(nlp.lower + 0.2, nlp.upper - 0.2)
    return nlp, v


def central_differences(fn, v, h=1e-6):
    return np.stack(
        [(np.atleast_1d(fn(v + h * e)) - np.atleast_1d(fn(v - h * e))) / (2 * h) for e in np.eye(len(v))],
        axis=-1,
    )


def test_exact_gradients_match_finite_differences_mechanistic():
    nlp, v = nlp_at_a_random_point(shooting_loop())
    grad = nlp.gradient(v)
    fd = central_differences(nlp.objective, v)[0]
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    jac = nlp.constraints_jacobian(v)
    fd_jac = central_differences(nlp.constraints, v)
    assert jac.shape == fd_jac.shape == (800, 20)
    np.testing.assert_allclose(jac, fd_jac, rtol=1e-5, atol=1e-6 * np.abs(fd_jac).max())


@needs("torch", "safetensors")
@pytest.mark.parametrize("surrogate", ["pinn", "picnn"])
def test_exact_gradients_match_finite_differences_surrogates(surrogate):
    nlp, v = nlp_at_a_random_point(shooting_loop(surrogate=surrogate, embedding="efe"))
    fd = central_differences(nlp.objective, v)[0]
    np.testing.assert_allclose(nlp.gradient(v), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    fd_jac = central_differences(nlp.constraints, v)
    np.testing.assert_allclose(
        nlp.constraints_jacobian(v), fd_jac, rtol=1e-5, atol=1e-6 * np.abs(fd_jac).max()
    )


def test_finite_difference_mode_leaves_derivatives_to_the_solver():
    nlp, _ = nlp_at_a_random_point(shooting_loop("finite-difference"))
    assert nlp.gradient is None and nlp.constraints_jacobian is None


@pytest.mark.slow
def test_exact_and_finite_difference_reach_the_same_first_objective(tmp_path):
    objectives = []
    for mode in ("exact", "finite-difference"):
        shooting_loop(mode).run(tmp_path / mode)
        step = read_jsonl(tmp_path / mode / "steps.jsonl")[0]
        assert step["status"] == "optimal"
        objectives.append(step["objective"])
    assert objectives[0] == pytest.approx(objectives[1], rel=1e-3)


def test_shooting_problem_sizes():
    loop = shooting_loop()
    assert loop.problem.n_variables == 20 and loop.problem.n_constraints == 2 * 40 * 10
    assert loop.experiment.resolved["backend"]["name"] == "scipy-slsqp"


def test_shooting_with_an_algebraic_backend_is_refused_with_the_valid_choices():
    with pytest.raises(IncompatibleCombinationError, match="backend: scipy-slsqp"):
        shooting_loop(backend="casadi-ipopt")


def test_shooting_with_explicit_constraints_is_refused_with_the_valid_choices():
    with pytest.raises(
        IncompatibleCombinationError, match=r"needs rollout-model.*embedding efe with backend scipy-slsqp"
    ):
        shooting_loop(surrogate="pinn", embedding="ece-fs")


@pytest.mark.slow
@pytest.mark.parametrize(
    "model", [{}, {"surrogate": "pinn", "embedding": "efe"}], ids=["mechanistic", "pinn"]
)
def test_benchmark_1_shooting_reaches_both_setpoints(model, tmp_path):
    summary = shooting_loop(steps=100, **model).run(tmp_path)
    steps = read_jsonl(tmp_path / "steps.jsonl")
    assert summary["n_failed"] == 0
    y = steps_array(steps, "y")[:, 0]
    assert abs(y[49] - 0.4) < 0.01 and abs(y[99] - 0.3) < 0.01
