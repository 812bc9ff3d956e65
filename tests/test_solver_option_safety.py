"""The solver options a configuration passes through can neither load code nor touch files: a library
or a file named there is refused in one line before anything is probed or built, no options file is
read from the working folder, and the log that file_print_level asks for goes into the run folder."""

import importlib.util
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_cli import run_cli

from surrogate_nmpc import build
from surrogate_nmpc.backends.option_passthrough import IPOPT_LOG, IPOPT_PASSED, IPOPT_REFUSED, RIPOPT_PASSED
from surrogate_nmpc.backends.pyomo_cyipopt import _ProbeProblem
from surrogate_nmpc.errors import ConfigError

#: Benchmark 1 over a short horizon: small problems, the options are under test
B1 = {"name": "b1", "options": {"prediction_horizon": 4, "control_horizon": 2}}
IPOPT_BACKENDS = ["casadi-ipopt", "pyomo-cyipopt", "pyomo-casadi", "pyomo-nl", "pynumero"]


@pytest.fixture
def planted_library(tmp_path):
    """A shared object whose constructor writes a marker file, and that marker's path (absent)."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler to build the planted library")
    marker, source, library = tmp_path / "constructor-ran", tmp_path / "planted.c", tmp_path / "libplanted.so"
    source.write_text(
        "#include <stdio.h>\n"
        "__attribute__((constructor)) static void planted(void) {\n"
        f'    FILE *f = fopen("{marker}", "w"); if (f) {{ fputs("ran", f); fclose(f); }}\n'
        "}\n"
    )
    subprocess.run([compiler, "-shared", "-fPIC", str(source), "-o", str(library)], check=True)
    # loaded, it would run: the marker the tests look for is a real witness
    subprocess.run([sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(library)!r})"], check=True)
    assert marker.read_text() == "ran"
    marker.unlink()
    return library, marker


def _needs(backend):
    """Skip where the backend's Ipopt is not installed."""
    for module in {"casadi-ipopt": ["casadi"], "pyomo-cyipopt": ["pyomo", "casadi", "cyipopt"]}[backend]:
        pytest.importorskip(module)


def _one_line_refusal(experiment, match):
    with pytest.raises(ConfigError, match=match) as info:
        build(experiment)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("backend", IPOPT_BACKENDS)
def test_a_library_path_is_refused_in_one_line_and_never_loaded(backend, planted_library):
    library, marker = planted_library
    for options in (
        {"options": {"hsllib": str(library)}},
        {"linear_solver": "ma27", "options": {"hsllib": str(library)}},
        {"linear_solver": "pardiso", "options": {"pardisolib": str(library)}},
    ):
        name = next(iter(options["options"]))
        _one_line_refusal(
            {"plant": B1, "backend": {"name": backend, "options": options}},
            rf"^backend\.options\.options: {name} is refused: it names a shared library that Ipopt loads",
        )
    assert not marker.exists()


def test_the_command_line_a_toml_file_and_a_bench_matrix_refuse_a_library_path(tmp_path, planted_library):
    library, marker = planted_library
    out = tmp_path / "out"
    by_set = run_cli(
        *("run", "b1", "--backend", "pyomo-cyipopt", "--steps", "1", "--out", str(out / "set")),
        *("--set", "backend.options.linear_solver=ma27"),
        *("--set", f'backend.options.options={{ hsllib = "{library}" }}'),
    )
    experiment = tmp_path / "experiment.toml"
    experiment.write_text(
        f'plant = "b1"\nsteps = 1\n[backend]\nname = "casadi-ipopt"\noptions = {{ options = {{ hsllib = "{library}" }} }}\n'
    )
    by_file = run_cli("run", "--config", str(experiment), "--out", str(out / "file"))
    matrix = tmp_path / "matrix.toml"
    matrix.write_text(
        textwrap.dedent(f"""\
            name = "planted"
            [[case]]
            plant = "b1"
            backend = {{ name = "casadi-ipopt", options = {{ options = {{ hsllib = "{library}" }} }} }}
        """)
    )
    by_bench = run_cli("bench", str(matrix), "--steps", "1", "--out", str(out / "bench"))
    for proc in (by_set, by_file, by_bench):
        assert proc.returncode != 0
        assert proc.stderr.count("\n") == 1 and "hsllib is refused" in proc.stderr, proc.stderr
    assert not marker.exists()


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_an_output_file_or_options_file_of_the_users_is_refused_and_left_untouched(backend, tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("keep me\n")
    for name, why in (("output_file", "Ipopt truncates and writes"), ("option_file_name", "Ipopt reads")):
        _one_line_refusal(
            {"plant": B1, "backend": {"name": backend, "options": {"options": {name: str(precious)}}}},
            rf"^backend\.options\.options: {name} is refused: it names .*{why}",
        )
    proc = run_cli(
        *("run", "b1", "--backend", backend, "--steps", "1", "--out", str(tmp_path / "run")),
        *("--set", f'backend.options.options={{ output_file = "{precious}", file_print_level = 12 }}'),
    )
    assert proc.returncode != 0 and proc.stderr.count("\n") == 1 and "output_file is refused" in proc.stderr
    assert precious.read_text() == "keep me\n"


def test_unknown_names_and_text_values_that_are_not_one_word_are_refused():
    _one_line_refusal(
        {"plant": B1, "backend": {"name": "casadi-ipopt", "options": {"options": {"HSLLIB": "x"}}}},
        r"'HSLLIB' is not among the solver options passed through",
    )
    # an nl-file solver reads `name=value` words from its command line: a value cannot hold another one
    _one_line_refusal(
        {
            "plant": B1,
            "backend": {"name": "pyomo-nl", "options": {"options": {"mu_strategy": "adaptive hsllib=x"}}},
        },
        r"mu_strategy = 'adaptive hsllib=x': a text value is one word",
    )
    # SciPy's SLSQP takes its three named options, nothing else
    with pytest.raises(ConfigError, match=r"backend\.options\.options: unknown option"):
        build(
            {
                "plant": B1,
                "transcriber": "shooting",
                "backend": {"name": "scipy-slsqp", "options": {"options": {"callback": "x"}}},
            }
        )


def test_a_solver_number_must_be_finite():
    """NaN or inf reached Ipopt as written: tol = nan failed every solve, max_iter = inf ended each
    at max_iterations, bound_push = nan was ignored, a tol of inf called rough solves optimal, and
    the summary recorded each as null."""
    for name, value in (("tol", "nan"), ("max_iter", "inf"), ("bound_push", "-inf")):
        _one_line_refusal(
            {"plant": B1, "backend": {"name": "casadi-ipopt", "options": {"options": {name: float(value)}}}},
            rf"^backend\.options\.options: {name} = {value}: a number passed through must be finite",
        )
    for backend, name in (("casadi-ipopt", "tol"), ("pyomo-nl", "max_wall_time"), ("scipy-slsqp", "ftol")):
        transcriber = "shooting" if backend == "scipy-slsqp" else "direct"
        experiment = {
            "plant": B1,
            "transcriber": transcriber,
            "backend": {"name": backend, "options": {name: float("inf")}},
        }
        _one_line_refusal(experiment, rf"^backend\.options\.{name}: Input should be a finite number")


def _first_solve_iterations(loop) -> int:
    x0, u0 = loop.plant.initial_state(), loop.plant.initial_input()
    result, _ = loop.problem.solve(x0, loop.plant.setpoint(60), u0, loop.problem.initial_guess(x0, u0))
    assert result.status.success
    return result.iterations


def _reads_options_file_when_not_told_otherwise(backend) -> int:
    """Iterations of a one-variable problem solved by the backend's Ipopt with its default
    option_file_name: the ipopt.opt of the working folder is read there (the control experiment)."""
    if backend == "pyomo-cyipopt":
        import cyipopt

        class Quartic(_ProbeProblem):
            def objective(self, w):
                return (w[0] - 1.0) ** 4 + (w[0] - 1.0) ** 2

            def gradient(self, w):
                return np.array([4.0 * (w[0] - 1.0) ** 3 + 2.0 * (w[0] - 1.0)])

        problem = cyipopt.Problem(n=1, m=0, problem_obj=Quartic(), lb=[-10.0], ub=[10.0])
        problem.add_option("sb", "yes")
        problem.add_option("print_level", 0)
        _, info = problem.solve(np.array([5.0]))
        return {-1: 1}.get(info["status"], 0)  # -1: Maximum_Iterations_Exceeded, at 1
    import casadi as ca

    x = ca.SX.sym("x")
    solver = ca.nlpsol(
        "s",
        "ipopt",
        {"x": x, "f": (x - 1) ** 4 + (x - 1) ** 2},
        {"ipopt": {"sb": "yes", "print_level": 0}, "print_time": False},
    )
    solver(x0=5.0)
    return solver.stats()["iter_count"]


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_an_ipopt_opt_in_the_working_folder_is_not_read(backend, tmp_path, monkeypatch):
    _needs(backend)
    monkeypatch.chdir(tmp_path)
    experiment = {"plant": B1, "backend": backend, "steps": 1}
    without = _first_solve_iterations(build(experiment))
    assert without > 1
    (tmp_path / "ipopt.opt").write_text(f"max_iter 1\noutput_file {tmp_path / 'written.log'}\n")
    assert _reads_options_file_when_not_told_otherwise(backend) == 1  # it would have been read
    (tmp_path / "written.log").unlink(missing_ok=True)
    loop = build(experiment)
    assert _first_solve_iterations(loop) == without
    assert not (tmp_path / "written.log").exists()
    assert loop.problem.solver_info()["ipopt_options"]["option_file_name"] == ""


def test_the_probes_read_no_ipopt_opt_of_the_working_folder_either(tmp_path, monkeypatch):
    """The Ipopts the library makes beside the run's read no options file: the version probe (every
    casadi summary) and the linear-solver probes (a linear_solver this Ipopt lacks is refused naming
    those it has); an ipopt.opt's output_file would truncate a file of the user's."""
    pytest.importorskip("casadi")
    from surrogate_nmpc.backends.casadi_ipopt import bundled_ipopt_version
    from surrogate_nmpc.backends.ipopt_options import available_linear_solvers

    monkeypatch.chdir(tmp_path)
    precious = tmp_path / "precious.txt"
    precious.write_text("keep me\n")
    (tmp_path / "ipopt.opt").write_text(f"output_file {precious}\n")
    bundled_ipopt_version.__wrapped__()  # uncached: this process may have asked already
    from surrogate_nmpc.backends.casadi_ipopt import probe_casadi_ipopt

    probes = [probe_casadi_ipopt]
    if importlib.util.find_spec("cyipopt") is not None:
        from surrogate_nmpc.backends.pyomo_cyipopt import probe_cyipopt

        probes.append(probe_cyipopt)
    for probe in probes:
        assert "mumps" in available_linear_solvers(probe)
    assert precious.read_text() == "keep me\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ipopt.opt", "precious.txt"]


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_file_print_level_writes_the_log_into_the_run_folder(backend, tmp_path, monkeypatch):
    _needs(backend)
    monkeypatch.chdir(tmp_path)
    loop = build({"plant": B1, "backend": {"name": backend, "options": {"options": {"file_print_level": 5}}}})
    summary = loop.run(tmp_path / "run", n_steps=2)
    log = tmp_path / "run" / IPOPT_LOG
    assert summary["solver"]["ipopt_options"]["output_file"] == str(log)
    assert len(re.findall(r"Number of Iterations", log.read_text())) == 2  # both solves
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing in the working folder


def _installed_ipopt_options(tmp_path) -> dict[str, dict[str, str]]:
    """Each installed Ipopt's documented options (name -> its documentation text), printed by
    print_options_documentation into a file of the test's own folder. casadi's Ipopt is there
    wherever an Ipopt backend but pynumero is; cyipopt's where pyomo-cyipopt is."""
    pytest.importorskip("casadi")
    documented = {}
    options = {
        "print_options_documentation": "yes",
        "print_options_mode": "text",
        "print_advanced_options": "yes",
    }
    options |= {"max_iter": 0, "sb": "yes", "print_level": 0, "file_print_level": 5, "option_file_name": ""}
    import casadi as ca

    x = ca.SX.sym("x")
    text = tmp_path / "casadi.txt"
    solver = ca.nlpsol(
        "doc",
        "ipopt",
        {"x": x, "f": x**2},
        {"ipopt": {**options, "output_file": str(text)}, "print_time": False},
    )
    solver(x0=0.0)
    documented["casadi"] = text
    try:
        import cyipopt
    except ImportError:
        pass
    else:
        text = tmp_path / "cyipopt.txt"
        problem = cyipopt.Problem(n=1, m=0, problem_obj=_ProbeProblem(), lb=[-1.0], ub=[1.0])
        for key, value in {**options, "output_file": str(text)}.items():
            problem.add_option(key, value)
        problem.solve(np.array([0.0]))
        documented["cyipopt"] = text
    entries = {}
    for which, text in documented.items():
        blocks = re.split(r"\n(?=[a-z][a-z0-9_]+ +(?:\(|-?[0-9]|-inf))", text.read_text())
        entries[which] = {b.split()[0]: b for b in blocks[1:]}
        assert "tol" in entries[which] and len(entries[which]) > 200
    return entries


def test_the_allowlist_holds_against_the_installed_ipopts_options(tmp_path):
    installed = _installed_ipopt_options(tmp_path)
    known = set().union(*installed.values())
    # every name passed or refused is an option of an installed Ipopt (sb: its undocumented "no banner")
    assert IPOPT_PASSED - known == {"sb"} and set(IPOPT_REFUSED) <= known
    assert not IPOPT_PASSED & set(IPOPT_REFUSED)
    #: options passed whose description names a file or a library, read one by one: a level, a size
    #: and a switch of the library's log or of a linear solver
    reviewed = {"file_print_level", "ma77_file_size", "pardiso_iterative"}
    for which, documented in installed.items():
        for name, doc in documented.items():
            summary = " ".join(doc.splitlines()[1:3]).lower()
            takes_any_text = re.search(r"^\s+- \*\s", doc, re.M) is not None
            if takes_any_text:  # a file name or a library name
                assert name in IPOPT_REFUSED and name not in IPOPT_PASSED, (which, name)
            if name in IPOPT_PASSED and re.search(r"\bfile|librar", summary):
                assert name in reviewed, (which, name, summary)


def test_the_ipopt_executable_reads_an_empty_options_file_of_its_own(tmp_path, monkeypatch):
    pytest.importorskip("pyomo")
    from surrogate_nmpc.backends import pyomo_nl

    monkeypatch.setattr(pyomo_nl, "resolve_solver", lambda name: "ipopt")  # no executable needed to build
    monkeypatch.chdir(tmp_path)
    options = {"solver": "ipopt", "options": {"file_print_level": 5}}
    nlp = build({"plant": B1, "backend": {"name": "pyomo-nl", "options": options}}).problem.nlp
    given = nlp.solver.options
    assert Path(given["option_file_name"]).read_text() == "" and "output_file" not in given
    nlp.log_into(tmp_path / "run")
    assert nlp.solver.options["output_file"] == str(tmp_path / "run" / IPOPT_LOG)
    with pytest.raises(ConfigError, match=r"cannot take output_file = .*a path with a space"):
        nlp.log_into(tmp_path / "my run")


def test_the_nl_file_solvers_temporary_folder_goes_with_its_problem():
    """pyomo-nl's folder for the solver's log and empty options file was left in /tmp by every build."""
    pytest.importorskip("pyomo")
    import gc

    loop = build({"plant": B1, "backend": "pyomo-nl"})
    folder = loop.problem.nlp._log_dir
    assert folder.is_dir()
    del loop
    gc.collect()
    assert not folder.exists()


def test_the_ripopt_allowlist_is_ripopts_own_option_list():
    pytest.importorskip("pyomo_ripopt")
    from pyomo_ripopt.ripopt_solver import _bundled_binary

    if _bundled_binary() is None:
        pytest.skip("pyomo-ripopt without its bundled binary")
    help_text = subprocess.run([_bundled_binary(), "--help"], capture_output=True, text=True).stdout
    documented = set(re.findall(r"^\s+([a-z][a-z0-9_]+)=<", help_text, re.M))
    assert "tol" in documented and RIPOPT_PASSED <= documented
    assert (
        documented - IPOPT_PASSED == RIPOPT_PASSED
    )  # every ripopt option beyond Ipopt's names, each a number or word


def test_every_fatrop_option_passed_through_is_one_the_installed_fatrop_takes():
    """FATROP_PASSED names only options of fatrop's (each a number: none names a file); a name it
    does not know is refused by the allowlist before fatrop sees it."""
    pytest.importorskip("casadi")
    from surrogate_nmpc.backends.casadi_fatrop import probe_fatrop
    from surrogate_nmpc.backends.option_passthrough import FATROP_PASSED

    integers = {"max_iter", "acceptable_iter", "print_level", "max_soc", "max_filter_resets"}
    integers |= {"mu_allow_fast_monotone_decrease"}  # a flag: 0 or 1
    for name in sorted(FATROP_PASSED):
        value = 1 if name in integers or name.startswith("linsol_") or "iter" in name else 0.5
        assert probe_fatrop({name: value}) is None, name
    assert "not supported" in probe_fatrop({"warm_start_init_point": 1})
