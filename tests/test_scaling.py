"""Scaling sweeps: `[[sweep]]` tables expand to one case per (combination, value), bad ones are refused
in one line naming the table, and a swept bench writes scaling.csv/.md and its log-log figure, which
`report` rebuilds from the records."""

import csv
import subprocess
import sys

import numpy as np
import pytest
from conftest import assert_report_rebuilds, needs

from surrogate_nmpc.bench.matrix import expand, load_matrix, matrix_from_dict
from surrogate_nmpc.bench.scaling import fitted_slope
from surrogate_nmpc.cli import main
from surrogate_nmpc.errors import ConfigError

#: P in 3 values for 2 combinations (control horizons 2 and 4, so that P = 4 is allowed), on the
#: backend whose workers start fastest
TINY_SWEEP = """
name = "tiny-sweep"
steps = 2

[[sweep]]
parameter = "plant.options.prediction_horizon"
values = [4, 6, 8]
plants = [{ name = "b1", options = { control_horizon = 2 } }, { name = "b1", options = { control_horizon = 4 } }]
backends = ["casadi-ipopt"]
"""

SWEEP = {
    "parameter": "plant.options.prediction_horizon",
    "values": [10, 20],
    "plants": ["b1"],
    "backends": ["casadi-ipopt"],
}


def test_a_sweep_is_one_case_per_combination_and_value_with_its_own_id(registry):
    grid = {**SWEEP, "surrogates": [None, "pinn"], "embeddings": ["mechanistic", "efe"]}
    cases = expand(matrix_from_dict({"name": "s", "sweep": [grid]}, "s.toml"), registry)
    assert [c.id for c in cases] == [
        "b1-mechanistic-casadi-ipopt-direct-prediction_horizon=10",
        "b1-mechanistic-casadi-ipopt-direct-prediction_horizon=20",
        "b1-pinn-efe-casadi-ipopt-direct-prediction_horizon=10",
        "b1-pinn-efe-casadi-ipopt-direct-prediction_horizon=20",
    ]
    assert [c.experiment["plant"]["options"]["prediction_horizon"] for c in cases] == [10, 20, 10, 20]
    assert [(c.sweep.combination, c.sweep.value) for c in cases[2:]] == [
        ("b1-pinn-efe-casadi-ipopt-direct", 10),
        ("b1-pinn-efe-casadi-ipopt-direct", 20),
    ]
    assert [c.baseline for c in cases] == [True, False, False, False]


def test_the_builtin_scaling_matrices_sweep_horizon_and_nodes_for_every_strategy(registry):
    strategies = {
        ("direct transcription", "mechanistic"),
        *((approach, model) for approach in ("EFE", "ECE-FS", "ECE-RS") for model in ("PINN", "PICNN")),
    }
    for plant in ("b1", "b2"):
        cases = expand(load_matrix(f"scaling-{plant}"), registry)
        assert len({c.id for c in cases}) == len(cases)
        # the horizon network (beyond the paper) is made for one horizon and grid: its other
        # horizons are cases too, "not applicable" when run; it has no sweep over the nodes
        horizon_network = ("condensed", "HORIZON")
        for option, values, swept_strategies in (
            ("prediction_horizon", [10, 20, 40, 80], strategies | {horizon_network}),
            ("n_nodes", [20, 40], strategies),
        ):
            swept = [c for c in cases if c.sweep.parameter == f"plant.options.{option}"]
            assert {(c.approach, c.model) for c in swept} == swept_strategies
            for strategy in swept_strategies:
                own = [c for c in swept if (c.approach, c.model) == strategy]
                assert [c.sweep.value for c in own] == values, (plant, option, strategy)
        # 10 nodes is the horizon sweep's case at the default P = 40, a point of both curves
        for case in cases:
            shared = (
                case.sweep.value == 40
                and case.sweep.parameter.endswith("prediction_horizon")
                and (case.approach, case.model) != horizon_network
            )
            also = [(p.combination, p.parameter, p.value) for p in case.sweep.also]
            assert also == ([(case.sweep.combination, "plant.options.n_nodes", 10)] if shared else []), (
                case.id
            )


BAD_SWEEPS = {
    "unknown option": (
        {"parameter": "plant.options.horizon"},
        "sweep.0: plant.options.horizon: plant 'b1' has no option 'horizon'",
    ),
    "not a component option": (
        {"parameter": "plant.horizon"},
        "sweep.0: parameter 'plant.horizon' must read <component>.options.<option>",
    ),
    "component not in the combination": (
        {"parameter": "surrogate.options.model"},
        "sweep.0: surrogate.options.model: combination 'b1-mechanistic-casadi-ipopt-direct' has no surrogate",
    ),
    "empty values": ({"values": []}, "sweep.0.values: List should have at least 1 item"),
    "value of the wrong type": (
        {"values": [10, "long"]},
        "sweep.0: plant.options.prediction_horizon: Input should be a valid integer",
    ),
    "value out of range": (
        {"values": [10, -1]},
        "sweep.0: plant.options.prediction_horizon: Input should be greater than 0",
    ),
    "value the plant refuses": (
        {"values": [5]},
        "sweep.0: plant.options: Value error, control_horizon (10) cannot exceed prediction_horizon (5)",
    ),
    "a table as value": (
        {"values": [{"a": 1}]},
        "sweep.0.values: each value must be a number, a string or a boolean",
    ),
}


@pytest.mark.parametrize("bad", BAD_SWEEPS)
def test_bad_sweep_tables_are_refused_in_one_line_naming_the_table(registry, bad):
    change, message = BAD_SWEEPS[bad]
    with pytest.raises(ConfigError) as refused:
        expand(matrix_from_dict({"name": "m", "sweep": [{**SWEEP, **change}]}, "m.toml"), registry)
    assert message in str(refused.value) and "\n" not in str(refused.value), str(refused.value)


def test_a_bad_sweep_stops_the_bench_before_anything_runs(tmp_path, capsys):
    matrix = tmp_path / "m.toml"
    matrix.write_text(TINY_SWEEP.replace("prediction_horizon", "prediction_horizn"))
    out = tmp_path / "out"
    code = main(["bench", str(matrix), "--out", str(out), "--quiet", "--no-figures"])
    err = capsys.readouterr().err.splitlines()
    assert (
        code == 2
        and len(err) == 1
        and "sweep.0: plant.options.prediction_horizn: plant 'b1' has no option" in err[0]
    ), err
    assert not out.exists()


def test_the_fitted_slope_is_the_power_of_the_growth():
    values = np.array([10, 20, 40, 80])
    assert fitted_slope(values, 0.003 * values**1.5) == pytest.approx(1.5)
    assert fitted_slope(values, 0.2 + 0 * values) == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(fitted_slope([10], [0.1])) and np.isnan(fitted_slope([10, 10], [0.1, 0.2]))
    # a case without a solve time (NaN) is left out of the fit
    assert fitted_slope([10, 20, 40], [1.0, 4.0, float("nan")]) == pytest.approx(2.0)


@needs("matplotlib")
def test_a_tiny_sweep_writes_its_scaling_table_and_figure_and_report_rebuilds_them(tmp_path):
    matrix = tmp_path / "sweep.toml"
    matrix.write_text(TINY_SWEEP)
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "surrogate_nmpc.cli",
            "bench",
            str(matrix),
            "--out",
            str(out),
            "--jobs",
            "2",
            "--no-figures",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    with (out / "scaling.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert (
        len(rows) == 6 and {r["state"] for r in rows} == {"completed"} and {r["steps"] for r in rows} == {"2"}
    )
    combinations = list(dict.fromkeys(r["combination"] for r in rows))
    assert combinations == [
        "b1-control_horizon=2-mechanistic-casadi-ipopt-direct",
        "b1-control_horizon=4-mechanistic-casadi-ipopt-direct",
    ]
    for combination in combinations:
        own = [r for r in rows if r["combination"] == combination]
        assert [r["value"] for r in own] == ["4", "6", "8"]
        # the problem grows with the horizon, both in variables and in constraints
        for key in ("variables", "constraints"):
            sizes = [int(r[key]) for r in own]
            assert sizes == sorted(sizes) and len(set(sizes)) == 3, (key, sizes)
        assert all(float(r["avg_s"]) > 0 and float(r["first_s"]) > 0 for r in own)
    text = (out / "scaling.md").read_text()
    slopes = [line for line in text.splitlines() if "| 4, 6, 8 |" in line]
    assert len(slopes) == 2 and all(line.rstrip(" |").split("|")[-1].strip() for line in slopes), slopes
    # the bench wrote no figures: `report` draws them, and writes the same tables again
    assert_report_rebuilds(out, ("scaling.md", "scaling.csv", "table3.md", "table3.csv"), figures=True)
    assert (out / "scaling_b1_prediction_horizon.png").stat().st_size > 10_000


def test_slopes_fit_every_case_with_an_average_and_name_the_combinations_without_one():
    from surrogate_nmpc.bench.scaling import markdown_slopes

    def row(combination, value, avg_s, state="completed"):
        return {
            "benchmark": "b1",
            "parameter": "plant.options.n_nodes",
            "combination": combination,
            "value": value,
            "avg_s": avg_s,
            "first_s": 2 * avg_s,
            "state": state,
        }

    rows = [
        row("grows", 10, 0.1),
        row("grows", 20, 0.4),
        row("grows", 40, 1.6, state="time limit"),  # stopped after two steps: its average still counts
        row("cannot-build", 10, 0.1),
        row("cannot-build", 20, float("nan"), state="failed"),
        row("never-built", 20, float("nan"), state="failed"),
    ]
    text = markdown_slopes(rows)
    assert "| b1 | plant.options.n_nodes | grows | 10, 20, 40 | 2.00 | 2.00 |" in text
    assert "| cannot-build | 10 |  |  |" in text and "| never-built | none measured |  |  |" in text


@needs("matplotlib")
def test_a_sweep_over_the_grid_draws_every_figure_comparing_only_runs_on_the_same_grid(tmp_path, registry):
    """Runs of one plant on 4 and 6 nodes, the baseline on 4: the distance figure (states compared node
    by node) leaves the other grid out instead of failing, and the scaling figure is drawn."""
    from surrogate_nmpc import build
    from surrogate_nmpc.bench.report import load_records
    from surrogate_nmpc.plots import write_figures, write_scaling_figures
    from surrogate_nmpc.records.json_files import write_json

    matrix = {
        "name": "grid",
        "steps": 2,
        "sweep": [{**SWEEP, "parameter": "plant.options.n_nodes", "values": [4, 6]}],
        "case": [
            {"id": "base", "plant": {"name": "b1", "options": {"prediction_horizon": 12, "n_nodes": 4}}}
        ],
    }
    matrix["sweep"][0]["plants"] = [{"name": "b1", "options": {"prediction_horizon": 12}}]
    cases = expand(matrix_from_dict(matrix, "grid.toml"), registry)
    for case in cases:
        build(case.experiment).run(tmp_path / case.id)
    write_json(tmp_path / "cases.json", [c.model_dump(mode="json") for c in cases])
    records = load_records(tmp_path)
    drawn = {p.name for p in write_figures(records, tmp_path) + write_scaling_figures(records, tmp_path)}
    assert {"fig11_trajectory_distance_b1.png", "scaling_b1_n_nodes.png"} <= drawn


def test_the_sweep_example_in_the_docs_expands(registry):
    from pathlib import Path

    import tomllib

    text = (Path(__file__).parents[1] / "docs" / "benchmarks.md").read_text()
    example = text.split("## Scaling", 1)[1].split("```toml", 1)[1].split("```", 1)[0]
    cases = expand(matrix_from_dict(tomllib.loads(example), "docs"), registry)
    assert len(cases) == 8 and "b1-pinn-efe-pyomo-cyipopt-direct-prediction_horizon=20" in {
        c.id for c in cases
    }


#: the mechanistic model at P = 4 and on 20 nodes (its 10 nodes: the P = 4 case), and the shipped b1
#: PINN (trained for 10 nodes) on 10 and 20 nodes
NODES_SWEEP = """
name = "nodes-sweep"
steps = 2

[[sweep]]
parameter = "plant.options.prediction_horizon"
values = [4]
plants = [{ name = "b1", options = { control_horizon = 2 } }]
backends = ["casadi-ipopt"]

[[sweep]]
parameter = "plant.options.n_nodes"
values = [20]
plants = [{ name = "b1", options = { prediction_horizon = 4, control_horizon = 2 } }]
backends = ["casadi-ipopt"]

[[sweep]]
parameter = "plant.options.n_nodes"
values = [10, 20]
plants = [{ name = "b1", options = { prediction_horizon = 4, control_horizon = 2 } }]
surrogates = ["pinn"]
embeddings = ["efe"]
backends = ["casadi-ipopt"]
"""


def test_a_surrogate_swept_past_its_grid_is_a_not_applicable_row_and_the_bench_exits_0(tmp_path, capsys):
    matrix = tmp_path / "nodes.toml"
    matrix.write_text(NODES_SWEEP)
    out = tmp_path / "out"
    args = ["bench", str(matrix), "--out", str(out), "--jobs", "2", "--quiet", "--no-figures"]
    assert main(args) == 0, capsys.readouterr().err[-3000:]
    with (out / "scaling.csv").open() as fh:
        rows = {(r["combination"], r["value"]): r for r in csv.DictReader(fh)}
    plant = "b1-control_horizon=2-prediction_horizon=4"
    mechanistic, pinn = f"{plant}-mechanistic-casadi-ipopt-direct", f"{plant}-pinn-efe-casadi-ipopt-direct"
    assert {rows[mechanistic, v]["state"] for v in ("10", "20")} == {"completed"}
    # 10 nodes at P = 4 is the horizon sweep's case: run once, a row of both curves
    assert rows[mechanistic, "10"]["message"] == "the prediction_horizon = 4 case of its sweep"
    assert (
        rows[mechanistic, "10"]["avg_s"]
        == rows["b1-control_horizon=2-mechanistic-casadi-ipopt-direct", "4"]["avg_s"]
    )
    assert rows[pinn, "10"]["state"] == "completed"
    assert (rows[pinn, "20"]["state"], rows[pinn, "20"]["message"]) == (
        "not applicable",
        "the pinn model was trained for n_nodes = 10, not 20",
    )
    assert (
        "| not applicable: the pinn model was trained for n_nodes = 10, not 20 |"
        in (out / "scaling.md").read_text()
    )
    assert "not applicable: the pinn model was trained for n_nodes = 10" in (out / "table3.md").read_text()
    skipped = out / f"{pinn}-n_nodes=20"
    assert sorted(p.name for p in skipped.iterdir()) == ["bench.json"]  # decided before anything ran
    before = (skipped / "bench.json").read_text()
    assert main([*args, "--resume"]) == 0
    assert (skipped / "bench.json").read_text() == before
    assert sorted(p.name for p in skipped.iterdir()) == ["bench.json"]


def test_a_model_for_other_physics_is_not_applicable_unless_mismatch_is_allowed(registry):
    from surrogate_nmpc.bench.runner import preflight
    from surrogate_nmpc.status import CaseState

    def plan(surrogate_options):
        sweep = {
            **SWEEP,
            "parameter": "plant.options.k",
            "values": [2.0],
            "surrogates": [{"name": "pinn", "options": surrogate_options}],
            "embeddings": ["efe"],
        }
        (case,) = expand(matrix_from_dict({"name": "s", "sweep": [sweep]}, "s.toml"), registry)
        return preflight(case, registry)

    assert plan({}) == (None, CaseState.NOT_APPLICABLE, "the pinn model was trained for k = 1.0, not 2.0")
    assert plan({"allow_config_mismatch": True}).steps == 100
