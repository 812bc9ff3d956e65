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
    loop = shooting_loop(surrogate=surrogate, embedding="efe")
    nlp, v = nlp_at_a_random_point(loop)
    fd = central_differences(nlp.objective, v)[0]
    np.testing.assert_allclose(nlp.gradient(v), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    fd_jac = central_differences(nlp.constraints, v)
    np.testing.assert_allclose(
        nlp.constraints_jacobian(v), fd_jac, rtol=1e-5, atol=1e-6 * np.abs(fd_jac).max()
    )
    after_a_line_search, _ = nlp_at_a_random_point(loop)  # the Jacobian starts from the cached rollout
    after_a_line_search.objective(v)
    np.testing.assert_allclose(after_a_line_search.gradient(v), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_the_rollout_cache_never_serves_another_point():
    """Objective and constraints at one point roll out once; any other point, however near, rolls out
    again, and coming back to a point gives that point's values, not the last point's."""
    loop = shooting_loop("finite-difference")
    nlp, v = nlp_at_a_random_point(loop)
    rollout, calls = loop.problem.rollout, []
    rollout_once = rollout.rollout
    rollout.rollout = lambda x0, u: calls.append(1) or rollout_once(x0, u)
    near, far = v.copy(), np.clip(v + 0.1, nlp.lower, nlp.upper)
    near[3] += 1e-9
    f_v, c_v = nlp.objective(v), nlp.constraints(v)
    assert len(calls) == 1
    f_near, c_near = nlp.objective(near), nlp.constraints(near)
    assert len(calls) == 2 and f_near != f_v and not np.array_equal(c_near, c_v)
    f_far = nlp.objective(far)
    assert f_far != pytest.approx(f_v, rel=1e-6)
    assert nlp.objective(v) == f_v and np.array_equal(nlp.constraints(v), c_v)
    assert nlp.objective(near) == f_near and len(calls) == 3
    fresh, _ = nlp_at_a_random_point(loop)  # a new NLP at the same initial state: nothing cached
    assert fresh.objective(far) == pytest.approx(f_far, rel=1e-12)


def test_the_horizon_rollout_follows_the_plant_step_by_step():
    """The shooting model of a method-of-lines plant (CVODES over the whole horizon in one call) is the
    plant's own RK45 step, repeated, to far below the controller's tolerances."""
    loop = shooting_loop()
    plant = loop.plant
    u_steps = np.random.default_rng(1).uniform(*plant.input_bounds(), (6, plant.n_inputs))
    x = [plant.initial_state()]
    for u in u_steps:
        x.append(plant.simulate(x[-1], u))
    np.testing.assert_allclose(loop.problem.rollout.rollout(x[0], u_steps), np.stack(x), rtol=0, atol=1e-7)
    states, a, b = plant.simulate_horizon_with_sensitivities(x[0], u_steps)
    assert a.shape == (6, 10, 10) and b.shape == (6, 10, 2)
    np.testing.assert_allclose(states, np.stack(x), rtol=0, atol=1e-7)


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
        IncompatibleCombinationError, match=r"needs rollout-model.*compatible choices are — embedding: efe"
    ):
        shooting_loop(surrogate="pinn", embedding="ece-fs", backend="scipy-slsqp")
    # on a backend that takes ECE, the way out is the direct transcription
    with pytest.raises(
        IncompatibleCombinationError,
        match=r"needs rollout-model.*compatible choices are — transcriber: direct",
    ):
        shooting_loop(surrogate="pinn", embedding="ece-fs", backend="casadi-ipopt")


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
