"""casadi-fatrop: the problem written stage by stage, its layout read from the sparsity, and closed
loops that agree with casadi-ipopt's; external equations differentiated by CasADi through callbacks."""

import numpy as np
import pytest
from conftest import read_jsonl

from surrogate_nmpc import build
from surrogate_nmpc.backends.stage_structure import stage_layout
from surrogate_nmpc.errors import ConfigError
from surrogate_nmpc.interfaces import Stages
from surrogate_nmpc.status import SolveStatus
from surrogate_nmpc.testing import closed_loop_differences

pytest.importorskip("casadi")

TIGHT = {"tol": 1e-10}


def _loop(plant, backend, steps, out, embedding="mechanistic", surrogate=None, plant_options=None, **options):
    experiment = {
        "plant": {"name": plant, "options": plant_options or {}},
        "embedding": {"name": embedding, "options": options.pop("embedding_options", {})},
        "backend": {"name": backend, "options": {**TIGHT, **options}},
        "steps": steps,
    }
    if surrogate:
        experiment["surrogate"] = surrogate
    loop = build(experiment)
    summary = loop.run(out)
    return loop, summary, read_jsonl(out / "steps.jsonl")


def _agree(plant, out, steps, **kwargs):
    """casadi-fatrop's closed loop against casadi-ipopt's, to 1e-6 of the bound ranges."""
    _, _, reference = _loop(plant, "casadi-ipopt", steps, out / "ipopt", **kwargs)
    loop, summary, records = _loop(plant, "casadi-fatrop", steps, out / "fatrop", **kwargs)
    assert all(r["status"] == "optimal" for r in records), [r["message"] for r in records]
    du, dy = closed_loop_differences(loop.plant, records, reference)
    assert du < 1e-6 and dy < 1e-6, (du, dy)
    return loop, summary


# ---- the layout -------------------------------------------------------------------------------------
def _two_stages(extra_rows=(), extra_hessian=()):
    """Stage 0: state 0, control 1; stage 1: state 2; an auxiliary variable 3 of stage 0.
    Rows: 0 the dynamics x1 - F(x0, u0, a), 1 a path row of stage 0 (a - u0), 2 a path row on x1."""
    rows = [0, 0, 0, 0, 1, 1, 2, *(r for r, _ in extra_rows)]
    cols = [2, 0, 1, 3, 3, 1, 2, *(c for _, c in extra_rows)]
    h = [(0, 0), (1, 1), (2, 2), (3, 3), *extra_hessian]
    stages = Stages(states=[np.array([0]), np.array([2])], controls=[np.array([1]), np.array([], dtype=int)])
    return (
        stages,
        (np.array(rows), np.array(cols)),
        (np.array([a for a, _ in h]), np.array([b for _, b in h])),
    )


def test_the_layout_orders_variables_and_rows_by_stage_and_finds_the_auxiliary_variables_stage():
    stages, jacobian, hessian = _two_stages()
    layout = stage_layout(stages, 4, 3, jacobian, hessian)
    assert layout.variable_order.tolist() == [0, 1, 3, 2]  # x0, u0, then the auxiliary, then x1
    assert layout.row_order.tolist() == [0, 1, 2]  # stage 0: dynamics, path; stage 1: path
    assert (layout.nx, layout.nu, layout.ng, layout.N) == ([1, 1], [2, 0], [1, 1], 1)
    assert layout.dynamics.tolist() == [0] and layout.next_states.tolist() == [3]


def test_the_layout_refuses_what_is_not_an_optimal_control_problem():
    stages, jacobian, hessian = _two_stages(extra_rows=[(1, 2)])  # a path row of stage 0 reaching x1 too
    with pytest.raises(
        ConfigError, match="dynamics rows set 2 of the 1 states of stage 1, each exactly once"
    ):
        stage_layout(stages, 4, 3, jacobian, hessian)
    stages, jacobian, hessian = _two_stages(extra_hessian=[(2, 1)])  # a cost coupling u0 and x1
    with pytest.raises(
        ConfigError, match="couples stages 1 and 0 in its second derivatives .variables 2 and 1."
    ):
        stage_layout(stages, 4, 3, jacobian, hessian)
    stages, jacobian, hessian = _two_stages()
    with pytest.raises(ConfigError, match="1 variables belong to no stage"):
        stage_layout(stages, 5, 3, jacobian, hessian)
    with pytest.raises(ConfigError, match="constraint row 3 depends on no variable"):
        stage_layout(stages, 4, 4, jacobian, hessian)


def test_an_implicit_step_written_as_dynamics_is_refused_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="not of the form x_\\{k\\+1\\} - F.*stages = 'lifted'"):
        build(
            {
                "plant": "b1",
                "backend": "casadi-fatrop",
                "transcriber": {"name": "direct", "options": {"stages": "explicit"}},
                "steps": 1,
            }
        ).run(tmp_path)


# ---- closed loops -----------------------------------------------------------------------------------
B1_SHORT = {"prediction_horizon": 10, "control_horizon": 3, "setpoint_changes": [[3, 0.3]]}


def test_mechanistic_closed_loop_agrees_with_casadi_ipopt_and_records_its_stages(tmp_path):
    loop, summary = _agree("b1", tmp_path, 6, plant_options=B1_SHORT)
    stages = summary["solver"]["stages"]
    # lifted: a stage's states are x_k (10) and the input before it (2), its controls u_k and x_next;
    # stage 0 holds the most path rows: x_0 = x0, u_last_0 = u_previous and the backward-Euler step
    assert stages == {"N": 10, "nx": 12, "nu": 12, "ng": 22}
    assert summary["solver"]["fatrop_options"]["tol"] == 1e-10


@pytest.mark.parametrize("options", [{}, {"evaluator": "casadi"}], ids=["torch-callbacks", "casadi-mx"])
def test_efe_closed_loop_agrees_with_casadi_ipopt(tmp_path, options):
    _agree(
        "b1",
        tmp_path,
        4,
        embedding="efe",
        surrogate="pinn",
        plant_options=B1_SHORT,
        embedding_options=options,
    )


@pytest.mark.parametrize("embedding", ["ece-rs", "ece-fs"])
def test_ece_closed_loops_agree_with_casadi_ipopt(tmp_path, embedding):
    short = {**B1_SHORT, "prediction_horizon": 4, "control_horizon": 2}
    _agree("b1", tmp_path, 3, embedding=embedding, surrogate="pinn", plant_options=short)


def test_a_warm_start_from_the_previous_solution_needs_fewer_iterations(tmp_path):
    """The solver starts where the plan says; from an optimum, with the barrier started small (an
    interior point otherwise pushes the start back into the interior), it needs fewer iterations."""
    backend = {"name": "casadi-fatrop", "options": {"options": {"mu_init": 1e-5}}}
    loop = build({"plant": {"name": "b1", "options": B1_SHORT}, "backend": backend, "steps": 1})
    problem, plant = loop.problem, loop.plant
    x0, u_prev = plant.initial_state(), plant.initial_input()
    setpoint = np.atleast_1d(plant.setpoint(0))
    cold, plan = problem.solve(x0, setpoint, u_prev, problem.initial_guess(x0, u_prev))
    warm, again = problem.solve(x0, setpoint, u_prev, plan)
    assert cold.status == warm.status == SolveStatus.OPTIMAL
    assert warm.iterations < cold.iterations
    assert np.abs(again.u - plan.u).max() < 1e-6


def test_fatrop_reports_its_iteration_limit_and_refuses_unknown_options(tmp_path):
    _, summary, records = _loop("b1", "casadi-fatrop", 1, tmp_path, plant_options=B1_SHORT, max_iter=2)
    assert records[0]["status"] == "max_iterations"
    with pytest.raises(ConfigError, match="'linear_solver' is not among the solver options passed through"):
        build(
            {
                "plant": "b1",
                "backend": {"name": "casadi-fatrop", "options": {"options": {"linear_solver": "ma27"}}},
            }
        )
