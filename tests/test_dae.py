"""The pyomo.dae statement of the PDE gives the same NLP as the array transcription."""

import numpy as np
import pytest
from conftest import needs

from surrogate_nmpc import build

pytestmark = needs("pyomo", "casadi", "cyipopt")


def _compiled(plant, transcriber, options=None):
    loop = build(
        {
            "plant": plant,
            "backend": "pyomo-cyipopt",
            "steps": 1,
            "transcriber": {"name": transcriber, "options": options or {}},
        }
    )
    return loop.problem.nlp


@pytest.mark.parametrize("plant", ["b1", "b2"])
def test_same_sizes_and_residuals_at_a_random_point(plant):
    array, dae = _compiled(plant, "direct"), _compiled(plant, "direct-dae")
    assert (dae.n_variables, dae.n_constraints) == (array.n_variables, array.n_constraints)
    rng = np.random.default_rng(3)
    params = {
        "x0": rng.uniform(0.3, 0.9, array.builder.parameters["x0"].shape),
        "setpoint": rng.uniform(0.3, 0.6, array.builder.parameters["setpoint"].shape),
        "u_previous": rng.uniform(0.2, 0.8, array.builder.parameters["u_previous"].shape),
    }
    w = rng.uniform(0.2, 1.0, array.n_variables)
    if plant == "b2":  # temperatures where the Arrhenius term is meaningful
        w = w * 20 + 300
    residuals = []
    for nlp in (array, dae):
        nlp.builder.set_parameters(params)
        c = nlp.compiled
        residuals.append(c.constraints(w, c.parameter_values()))
        assert [v.name for v in c.variables[: array.n_variables]]  # builder variables come first
    scale = np.maximum(1.0, np.abs(residuals[0]))
    np.testing.assert_allclose(residuals[1] / scale, residuals[0] / scale, rtol=0, atol=1e-10)


def test_without_elimination_the_solver_sees_derivative_variables():
    array = _compiled("b1", "direct")
    dae = _compiled("b1", "direct-dae", {"eliminate_derivatives": False})
    # dC/dt at t_1..t_P on z_0..z_10, dC/dz at every t on z_1..z_10, the z_0 values, and their equations
    assert dae.n_variables == array.n_variables + 40 * 11 + 41 * 10 + 41
    assert dae.n_constraints == array.n_constraints + 40 * 11 + 41 * 10 + 40


def test_a_plant_with_its_own_accumulation_is_refused():
    from surrogate_nmpc.errors import ConfigError
    from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
    from surrogate_nmpc.transcribers.dae import DaeConfig, DaeProblem

    class Accumulating(IsothermalPFRPlant):
        def accumulation(self, x, u, ops):
            return 2 * x

    from surrogate_nmpc.backends.pyomo_cyipopt import PyomoCyipoptBackend
    from surrogate_nmpc.embeddings.mechanistic import MechanisticEmbedding

    with pytest.raises(ConfigError, match="direct-dae"):
        DaeProblem(Accumulating(), MechanisticEmbedding(), PyomoCyipoptBackend(), None, DaeConfig())
