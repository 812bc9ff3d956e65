"""Gauss–Newton Hessians: the condensed transcription (the inputs as the only variables, solved by
Ipopt with the Gauss–Newton Hessian from the rollout's sensitivities; its optimum is the direct
transcription's), and efe's `hessian = "gauss-newton"` in the direct transcription."""

import numpy as np
import pytest
from conftest import read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.testing import closed_loop_differences
from surrogate_nmpc.transcribers.direct import held_inputs, tracking_objective

pytest.importorskip("casadi")

B1_SHORT = {"prediction_horizon": 10, "control_horizon": 3, "setpoint_changes": [[3, 0.3]]}


def _loop(transcriber, out, embedding="efe", surrogate="pinn", steps=5, **transcriber_options):
    experiment = {
        "plant": {"name": "b1", "options": B1_SHORT},
        "embedding": embedding,
        "backend": {"name": "casadi-ipopt", "options": {"tol": 1e-10}},
        "transcriber": {"name": transcriber, "options": transcriber_options},
        "steps": steps,
    }
    if embedding != "mechanistic":
        experiment["surrogate"] = surrogate
    loop = build(experiment)
    loop.run(out)
    return loop, read_jsonl(out / "steps.jsonl")


@pytest.mark.parametrize(
    "embedding, hessian, reference",
    [
        ("efe", "gauss-newton", ("direct", {})),
        ("efe", "limited-memory", ("direct", {})),
        # the mechanistic rollout is the plant's own simulator, not the backward-Euler step of the
        # direct transcription: the reference is the same condensed NLP with Ipopt's L-BFGS
        ("mechanistic", "gauss-newton", ("condensed", {"hessian": "limited-memory"})),
    ],
)
def test_the_condensed_closed_loop_is_the_same_nlps(tmp_path, embedding, hessian, reference):
    """Gauss–Newton or L-BFGS changes Ipopt's steps, not the optimality conditions: the same inputs as
    the direct transcription of the same step model."""
    _, expected = _loop(reference[0], tmp_path / "reference", embedding, **reference[1])
    loop, records = _loop("condensed", tmp_path / "condensed", embedding, hessian=hessian)
    assert all(r["status"] in ("optimal", "acceptable") for r in records)
    du, dy = closed_loop_differences(loop.plant, records, expected)
    assert du < 1e-5 and dy < 1e-5, (du, dy)
    assert loop.problem.n_variables == 3 * loop.plant.n_inputs  # the free moves only


def test_the_gauss_newton_hessian_is_that_of_the_linearized_outputs(tmp_path):
    """2 J^T W J from finite differences of the rolled-out outputs, plus the move penalty's Hessian from
    finite differences of the objective at fixed states (a quadratic: exact up to rounding)."""
    loop = build(
        {
            "plant": {"name": "b1", "options": B1_SHORT},
            "embedding": "efe",
            "surrogate": "pinn",
            "transcriber": "condensed",
            "steps": 1,
        }
    )
    problem, plant = loop.problem, loop.plant
    x0, u_prev = plant.initial_state(), plant.initial_input()
    setpoint = np.atleast_1d(plant.setpoint(0))
    nlp = problem._nlp(x0, setpoint, u_prev)
    rng = np.random.default_rng(0)
    lo, hi = nlp.lower, nlp.upper
    v = lo + (hi - lo) * rng.uniform(0.3, 0.7, size=lo.shape)
    gauss_newton = nlp.hessian(v, 0.5, np.zeros(problem.n_constraints))

    f_out, v_out = np.array(plant.OUTPUT_NODES).T
    moves = v.reshape(problem.M, -1)

    def outputs(w):
        x = problem.rollout.rollout(x0, held_inputs(w.reshape(problem.M, -1), problem.P))
        return x[:, f_out, v_out].ravel()

    h = 1e-6
    jac = np.stack([(outputs(v + h * e) - outputs(v - h * e)) / (2 * h) for e in np.eye(len(v))], axis=1)
    weights = np.tile(plant.output_weights(), problem.P + 1)
    fixed = problem.rollout.rollout(x0, held_inputs(moves, problem.P))

    def move_cost(w):
        return tracking_objective(plant, fixed, w.reshape(problem.M, -1), setpoint, u_prev)

    eye, step = np.eye(len(v)), 1e-3
    moves_hessian = np.array(
        [
            [
                (
                    move_cost(v + step * (a + b))
                    - move_cost(v + step * (a - b))
                    - move_cost(v - step * (a - b))
                    + move_cost(v - step * (a + b))
                )
                / (4 * step**2)
                for b in eye
            ]
            for a in eye
        ]
    )
    expected = 0.5 * (2 * jac.T @ (weights[:, None] * jac) + moves_hessian)
    assert np.allclose(gauss_newton, expected, rtol=1e-5, atol=1e-6 * np.abs(expected).max())


def test_condensed_needs_a_backend_that_solves_condensed_problems():
    from surrogate_nmpc.errors import IncompatibleCombinationError

    with pytest.raises(IncompatibleCombinationError, match="condensed-solver"):
        build({"plant": "b1", "backend": "scipy-slsqp", "transcriber": "condensed"})


@pytest.mark.parametrize("surrogate", ["pinn", "picnn"])
def test_forward_sensitivities_by_move_equal_the_chained_autograd_jacobians(surrogate):
    """The layer-by-layer forward pass along the moves applied so far gives what reverse-mode autograd
    of every step, chained and summed over the held steps, gives."""
    from surrogate_nmpc.embeddings.surrogate_rollout import SurrogateRollout
    from surrogate_nmpc.interfaces.embedding import to_moves

    loop = build(
        {
            "plant": {"name": "b1", "options": B1_SHORT},
            "embedding": "efe",
            "surrogate": surrogate,
            "transcriber": "condensed",
            "steps": 1,
        }
    )
    problem, plant = loop.problem, loop.plant
    structured = problem.rollout
    assert structured.derivatives is not None
    autograd = SurrogateRollout(structured.network, plant.state_shape)
    rng = np.random.default_rng(1)
    lo, hi = plant.input_bounds()
    moves = lo + (hi - lo) * rng.uniform(0.2, 0.8, size=(problem.M, plant.n_inputs))
    u_steps = held_inputs(moves, problem.P)
    x0 = plant.initial_state()
    states, by_move = structured.move_jacobian(x0, u_steps, problem.M)
    reference_states, by_step = autograd.rollout_jacobian(x0, u_steps)
    expected = to_moves(by_step, problem.M)
    assert np.allclose(states, reference_states, rtol=0, atol=1e-12)
    assert np.allclose(by_move, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())


@pytest.mark.parametrize(
    "embedding, backend", [("efe", "casadi-ipopt"), ("efe", "pyomo-cyipopt"), ("ece-rs", "casadi-ipopt")]
)
def test_a_gauss_newton_hessian_reaches_the_exact_hessians_closed_loop(tmp_path, embedding, backend):
    """Without the network's curvature Ipopt takes other steps to the same optimum."""
    loops = {}
    for hessian in ("exact", "gauss-newton"):
        experiment = {
            "plant": {"name": "b1", "options": B1_SHORT},
            "embedding": {"name": embedding, "options": {"hessian": hessian}},
            "surrogate": "pinn",
            "backend": {"name": backend, "options": {"tol": 1e-10}},
            "steps": 4,
        }
        loops[hessian] = build(experiment)
        loops[hessian].run(tmp_path / hessian)
    records = {h: read_jsonl(tmp_path / h / "steps.jsonl") for h in loops}
    assert all(r["status"] in ("optimal", "acceptable") for r in records["gauss-newton"])
    du, dy = closed_loop_differences(loops["exact"].plant, records["gauss-newton"], records["exact"])
    assert du < 1e-6 and dy < 1e-6, (du, dy)
    iterations = {h: [r["iterations"] for r in records[h]] for h in records}
    assert iterations["gauss-newton"] != iterations["exact"]  # other steps: the Hessian did change


@pytest.mark.parametrize(
    "embedding, backend, message",
    [
        ("efe", "casadi-fatrop", "efe's hessian = 'gauss-newton' on a stage-structured solver"),
        ("ece-rs", "casadi-fatrop", "ece-rs's hessian = 'gauss-newton' on a stage-structured solver"),
        ("ece-rs", "pyomo-cyipopt", "ece-rs's hessian = 'gauss-newton' on a Pyomo backend"),
    ],
)
def test_a_gauss_newton_hessian_where_it_cannot_work_is_refused_in_one_line(embedding, backend, message):
    from surrogate_nmpc.errors import ConfigError

    with pytest.raises(ConfigError, match=message):
        build(
            {
                "plant": "b1",
                "embedding": {"name": embedding, "options": {"hessian": "gauss-newton"}},
                "surrogate": "pinn",
                "backend": backend,
                "steps": 1,
            }
        )
