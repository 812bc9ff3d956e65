"""Flow in either direction: `upwind_difference(..., direction=-1)`, `ops.full_like`, direct-dae's
statement of a field flowing toward lower z, and the guard that refuses a transcription whose step
equations are not the plant's step residual (issue 17, section 1)."""

import types

import numpy as np
import pytest
from conftest import needs
from counterflow_plant import CounterFlow  # examples/, the worked example of docs/writing-plugins.md

from surrogate_nmpc import Plant, build, hookimpl
from surrogate_nmpc.errors import IncompatibleCombinationError, PhysicsMismatchError
from surrogate_nmpc.physics.ops import NUMPY_OPS, ops_named
from surrogate_nmpc.physics.transport import upwind_difference
from surrogate_nmpc.plugins import load_registry
from surrogate_nmpc.testing import check_component, closed_loop_differences

pytestmark = needs("pyomo", "casadi", "cyipopt")


class FlippedHelper(CounterFlow):
    """The cold side written the old way, the forward helper on the reversed field: the same numbers on numpy,
    co-current physics where a transcriber substitutes its own derivative for the helper."""

    NAME = "test-counterflow-flipped"

    def cold_convection(self, t_c, ops):
        inlet = ops.full_like(t_c[..., -1:], self.config.t_cold_in)
        return _flip(upwind_difference(_flip(t_c), inlet, self.grid_spacing, ops))


def _flip(a):
    """a[..., ::-1], on torch tensors too (which take no negative steps)."""
    return a.flip(-1) if type(a).__module__.startswith("torch") else a[..., ::-1]


class NoGridSpacing(CounterFlow):
    NAME = "test-counterflow-no-grid"

    @property
    def grid_spacing(self):
        return Plant.grid_spacing.fget(self)  # the default, which declares none

    def cold_convection(self, t_c, ops):
        return upwind_difference(
            t_c, self.config.t_cold_in, self.config.length / self.config.n_nodes, ops, -1
        )

    def setpoint(self, k):
        """A fixed one: the example's comes from its steady state, whose physics reads the grid
        spacing this plant lacks (the assembly checks the schedule against the bounds)."""
        return np.array([340.0])


@pytest.fixture(scope="module")
def registry():
    plugin = types.ModuleType("flow_direction_plants")
    plugin.surrogate_nmpc_register_plants = hookimpl(lambda: [CounterFlow, FlippedHelper, NoGridSpacing])
    return load_registry(extra_plugins=[plugin], autoload=False)


def _loop(registry, plant, transcriber, backend):
    return build({"plant": plant, "transcriber": transcriber, "backend": backend}, registry)


def _records(loop, tmp_path, name):
    records = []
    loop.run(tmp_path / name, on_step=records.append)
    assert all(r.status in ("optimal", "acceptable") for r in records), [r.status for r in records]
    return records


# ---- the helper ---------------------------------------------------------------------------------------
def test_upwind_difference_in_both_directions_on_every_array_type():
    import casadi as ca
    import torch

    rng = np.random.default_rng(1)
    field, inlet = rng.uniform(1, 2, (3, 5)), rng.uniform(1, 2, (3, 1))
    forward = upwind_difference(field, inlet, 0.5, NUMPY_OPS)
    backward = upwind_difference(field, inlet, 0.5, NUMPY_OPS, direction=-1)
    np.testing.assert_allclose(forward[:, 0], (field[:, 0] - inlet[:, 0]) / 0.5)
    np.testing.assert_allclose(forward[:, 1:], (field[:, 1:] - field[:, :-1]) / 0.5)
    np.testing.assert_allclose(backward[:, -1], (field[:, -1] - inlet[:, 0]) / 0.5)
    np.testing.assert_allclose(backward[:, :-1], (field[:, :-1] - field[:, 1:]) / 0.5)
    # the old way of writing the reverse flow gives the same numbers on numpy
    np.testing.assert_allclose(upwind_difference(field[:, ::-1], inlet, 0.5, NUMPY_OPS)[:, ::-1], backward)
    # a number as the inlet is a constant column (ops.full_like)
    np.testing.assert_allclose(
        upwind_difference(field, 1.5, 0.5, NUMPY_OPS, -1),
        upwind_difference(field, np.full((3, 1), 1.5), 0.5, NUMPY_OPS, -1),
    )
    got = upwind_difference(torch.tensor(field), 1.5, 0.5, ops_named("torch"), -1).numpy()
    np.testing.assert_allclose(got, upwind_difference(field, 1.5, 0.5, NUMPY_OPS, -1), rtol=1e-14)
    x = ca.SX.sym("x", 5)
    entries = np.array(ca.vertsplit(x), dtype=object)
    expr = upwind_difference(entries, 1.5, 0.5, ops_named("casadi"), -1)
    value = ca.Function("f", [x], [ca.vertcat(*expr)])(field[0])
    np.testing.assert_allclose(np.array(value).ravel(), upwind_difference(field[0], 1.5, 0.5, NUMPY_OPS, -1))
    with pytest.raises(ValueError, match="direction must be"):
        upwind_difference(field, inlet, 0.5, NUMPY_OPS, direction=0)


def test_full_like_on_every_ops():
    import torch

    assert NUMPY_OPS.full_like(np.zeros((2, 1)), 3.0).tolist() == [[3.0], [3.0]]
    assert ops_named("torch").full_like(torch.zeros(2, 1, dtype=torch.float64), 3.0).tolist() == [
        [3.0],
        [3.0],
    ]
    for name in ("casadi", "pyomo"):
        out = ops_named(name).full_like(np.empty((2, 1), dtype=object), 3.0)
        assert out.dtype == object and out.tolist() == [[3.0], [3.0]]


# ---- the counter-current plant on every transcriber -------------------------------------------------------
def test_a_counter_current_plant_gives_one_closed_loop_on_every_transcriber(registry, tmp_path):
    plant = registry.get("plant", "hx-counterflow").cls()
    reference = _records(_loop(registry, "hx-counterflow", "direct", "casadi-ipopt"), tmp_path, "direct")
    dae = _records(_loop(registry, "hx-counterflow", "direct-dae", "pyomo-cyipopt"), tmp_path, "dae")
    shooting = _records(_loop(registry, "hx-counterflow", "shooting", "scipy-slsqp"), tmp_path, "shooting")
    assert max(closed_loop_differences(plant, dae, reference)) < 1e-6
    assert max(closed_loop_differences(plant, shooting, reference)) < 2e-3  # SLSQP stops sooner
    # the controller moves toward the setpoint (3 K above the start): the loop is not trivially equal
    assert reference[-1].y[0] - reference[0].y[0] > 0.5


def test_direct_dae_without_elimination_states_the_reversed_inlet(registry, tmp_path):
    plant = registry.get("plant", "hx-counterflow").cls()
    reference = _records(_loop(registry, "hx-counterflow", "direct", "casadi-ipopt"), tmp_path, "direct")
    loop = _loop(
        registry,
        "hx-counterflow",
        {"name": "direct-dae", "options": {"eliminate_derivatives": False}},
        "pyomo-cyipopt",
    )
    model = loop.problem.nlp.builder.model
    assert len(list(model.dae_z)) == plant.n_nodes + 2  # z_0 (hot inlet) .. z_{n+1} (cold inlet)
    assert max(closed_loop_differences(plant, _records(loop, tmp_path, "dae"), reference)) < 1e-5


# ---- the guard ------------------------------------------------------------------------------------------
def test_the_flipped_helper_is_refused_on_direct_dae_naming_field_and_node(registry, tmp_path):
    with pytest.raises(PhysicsMismatchError) as info:
        _loop(registry, "test-counterflow-flipped", "direct-dae", "pyomo-cyipopt")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(
        "direct-dae's step equations disagree with the step_residual of plant 'test-counterflow-flipped': "
        "field 'T_c' at node "
    )
    assert "direction=-1" in message
    # on direct the plant's own arrays are the NLP: it runs and agrees with the counter-current plant
    plant = registry.get("plant", "hx-counterflow").cls()
    flipped = _records(_loop(registry, "test-counterflow-flipped", "direct", "casadi-ipopt"), tmp_path, "f")
    reference = _records(_loop(registry, "hx-counterflow", "direct", "casadi-ipopt"), tmp_path, "r")
    assert max(closed_loop_differences(plant, flipped, reference)) < 1e-9


def test_check_plugin_runs_the_guard(registry):
    results = {r.name: r for r in check_component("plant", "test-counterflow-flipped", registry)}
    name = "direct-dae's step equations agree with step_residual"
    assert results[name].passed is False
    assert "field 'T_c' at node" in results[name].detail
    assert all(r.passed for n, r in results.items() if n != name), [r.line for r in results.values()]
    results = {r.name: r for r in check_component("plant", "hx-counterflow", registry)}
    assert all(r.passed for r in results.values()), [r.line for r in results.values()]


def test_a_plant_without_grid_spacing_is_refused_on_direct_dae_in_one_line(registry):
    with pytest.raises(IncompatibleCombinationError) as info:
        _loop(registry, "test-counterflow-no-grid", "direct-dae", "pyomo-cyipopt")
    assert str(info.value) == (
        "transcriber 'direct-dae' needs the plant's grid spacing: plant 'test-counterflow-no-grid' does not "
        "declare `grid_spacing` (the Δz of its uniform grid)"
    )
    (result,) = [
        r
        for r in check_component("plant", "test-counterflow-no-grid", registry)
        if r.name.startswith("direct-dae")
    ]
    assert result.passed is None and "grid_spacing" in result.detail


def test_an_upwind_difference_of_something_but_a_state_field_is_refused_on_direct_dae():
    from surrogate_nmpc.transcribers.dae import flow_directions

    class Scaled(CounterFlow):
        NAME = "test-counterflow-scaled"

        def cold_convection(self, t_c, ops):
            return upwind_difference(2 * t_c, 2 * self.config.t_cold_in, self.grid_spacing, ops, -1) / 2

    assert flow_directions(CounterFlow()) == {0: 1, 1: -1}
    with pytest.raises(IncompatibleCombinationError, match="states pyomo.dae's d/dz of state fields only"):
        flow_directions(Scaled())


def test_the_guard_passes_the_same_numbers_and_names_the_worst_entry():
    from surrogate_nmpc.transcribers.guard import compare_with_step_residual, guard_points

    plant = CounterFlow()
    points = guard_points(plant)
    exact = lambda xn, x, u: plant.step_residual(xn, x, u, NUMPY_OPS)  # noqa: E731
    assert compare_with_step_residual(plant, exact, "the same numbers") == 0.0

    def off_at_node_4(xn, x, u):
        r = exact(xn, x, u).copy()
        r[0, 4] += 1.0
        return r

    with pytest.raises(PhysicsMismatchError, match="field 'T_h' at node 4 differs by"):
        compare_with_step_residual(plant, off_at_node_4, "a stated step", points)
