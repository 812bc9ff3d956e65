"""Every fenced `bash`/`sh`/`shell`/`python` block of README.md and docs/*.md is run or, where running it would
take minutes or needs what the docs leave to the reader, checked as far as it can be without that.

What is *run* (in a temporary working folder, in this process):
- `surrogate-nmpc list-plugins …` and `surrogate-nmpc run …` lines, a run with `--steps 2` (the
  small-steps variant: a `--steps N` given is replaced) and `--out` in the temporary folder;
- Python blocks that start with an import, with `n_steps=N` replaced by `n_steps=2` and a
  `loop.run(folder)` given `n_steps=2`; the ONNX/OMLT block of docs/surrogates.md after exporting
  b1's PINN as the `OUT.onnx` it reads (skipped without onnx and omlt).
What is only *parsed*:
- the other `surrogate-nmpc` lines (`train`, `bench`, `report`, `check-plugin`, `validate-surrogate`,
  `export`, and `run --config FILE` of a file the docs leave to the reader): their argument list through
  the command's own argparse parser, which refuses an unknown flag or a bad value;
- a TOML file a command names by its path in the repository (`examples/experiment.toml`) must be
  there: `run --config` then runs it, and a `bench` matrix must expand to cases;
- `python SCRIPT …`: the script exists and compiles; `make TARGET`: the Makefile has the target;
  `pip install -e PATH`: PATH exists; `. .venv/bin/activate`: accepted as the set-up's step;
- Python fragments (methods, decorated functions, class bodies quoted from a plugin, or a block naming
  the reader's own `model`): compiled only (docs/writing-plugins.md's quoted blocks are compared with
  their files by test_examples.py).
A shell command of any other program fails the test, so a new kind of snippet gets classified here.
`console` blocks are output, not commands, and are not read.
"""

import importlib.util
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```", re.S | re.M)
#: subcommands whose documented lines are run (with --steps 2); the others are parsed
RUN = {"list-plugins", "run"}
#: python blocks compiled only, by file and a line they hold, and why
PYTHON_PARSE_ONLY = {
    ("bring-your-own-network.md", "from_torch(model,"): "needs the reader's own torch `model`",
    (
        "configuration.md",
        "load_run(",
    ): "reads the reader's own run and bench folders (test_analysis.py runs both loaders)",
    ("benchmarks.md", "SLURMCluster("): "needs dask-jobqueue and a SLURM cluster",
}


def blocks(*languages):
    found = []
    for path in DOCS:
        text = path.read_text(encoding="utf-8")
        for match in FENCE.finditer(text):
            if match.group(1) in languages:
                line = text[: match.start()].count("\n") + 1
                found.append(pytest.param(path, match.group(2), id=f"{path.name}:{line}"))
    return found


def shell_commands(body: str) -> list[list[str]]:
    """The commands of a shell block, comments dropped, continuation lines joined."""
    return [
        words
        for line in body.replace("\\\n", " ").splitlines()
        if (words := shlex.split(line, comments=True))
    ]


def small_run(argv: list[str], tmp_path: Path) -> list[str]:
    argv = list(argv)
    for flag, value in (("--steps", "2"), ("--out", str(tmp_path / f"out-{len(list(tmp_path.iterdir()))}"))):
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    return argv


def repository_files(argv: list[str]) -> list[str]:
    """The command with each TOML file it names by a path in the repository (`examples/…`, run from the
    repository root) made absolute, after checking that it is there: a reader pastes the line as it is.
    A bare name (`my-run.toml`) is a file the docs show for the reader to write."""
    checked = []
    for word in argv:
        if word.endswith(".toml") and "/" in word and not Path(word).is_absolute():
            assert (ROOT / word).is_file(), f"the docs name {word}, which is not in the repository"
            word = str(ROOT / word)
        checked.append(word)
    return checked


def check_shell(words: list[str], tmp_path: Path, capsys) -> None:
    from surrogate_nmpc.cli import build_parser, main

    program, *argv = words
    if program == "surrogate-nmpc":
        argv = repository_files(argv)
        missing_file = "--config" in argv and not Path(argv[argv.index("--config") + 1]).exists()
        if argv[0] == "bench" and argv[1].endswith(".toml") and Path(argv[1]).is_absolute():
            from surrogate_nmpc.bench.matrix import expand, load_matrix
            from surrogate_nmpc.plugins import load_registry

            assert expand(load_matrix(argv[1]), load_registry()), words  # a matrix with cases
        if argv[0] in RUN and not missing_file:
            if argv[0] == "run":
                argv = small_run(argv, tmp_path)
            status = main(argv)
            out, err = capsys.readouterr()
            assert status == 0, (words, err)
        else:
            build_parser().parse_args(argv)  # SystemExit on an unknown flag or a bad value
    elif program == "python":
        script = ROOT / argv[0]
        compile(script.read_text(encoding="utf-8"), str(script), "exec")
    elif program == "make":
        assert re.search(rf"^{re.escape(argv[0])}:", (ROOT / "Makefile").read_text(), re.M), words
    elif program == "pip":
        assert argv[:2] == ["install", "-e"] and (ROOT / argv[2]).exists(), words
    elif program == ".":
        assert argv == [".venv/bin/activate"], words
    else:
        raise AssertionError(f"a documented shell command of a program this test does not know: {words}")


@pytest.mark.parametrize(("path", "body"), blocks("bash", "sh", "shell"))
def test_shell_snippet(path, body, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", str(ROOT / ".venv" / "bin"), prepend=":")
    for words in shell_commands(body):
        check_shell(words, tmp_path, capsys)


def small_steps(code: str) -> str:
    code = re.sub(r"n_steps\s*=\s*\d+", "n_steps=2", code)
    return re.sub(r"(loop\.run\(\s*f?\"[^\"]*\")\s*\)", r"\1, n_steps=2)", code)


@pytest.mark.parametrize(("path", "body"), blocks("python"))
def test_python_snippet(path, body, tmp_path, monkeypatch):
    code = compile(small_steps(body), f"{path.name} snippet", "exec")
    first = body.lstrip().split("\n", 1)[0]
    fragment = not first.startswith(("import ", "from "))
    reason = next(
        (why for (name, held), why in PYTHON_PARSE_ONLY.items() if name == path.name and held in body), None
    )
    if fragment or reason:
        return  # compiled above: a fragment of a plugin's class, or it needs what the reader brings
    monkeypatch.chdir(tmp_path)
    if "OUT.onnx" in body:
        if any(importlib.util.find_spec(m) is None for m in ("onnx", "omlt")):
            pytest.skip("needs onnx and omlt")
        from surrogate_nmpc.cli import main

        assert main(["export", "b1", "--surrogate", "pinn", "--onnx", "OUT.onnx"]) == 0
    exec(code, {"__name__": "__snippet__"})
    if "loop.run(" in body:  # it ran: the records are there, two steps each
        written = list(tmp_path.glob("runs/*/steps.jsonl"))
        assert written and all(len(f.read_text().splitlines()) == 2 for f in written), written


def test_the_configuration_example_is_a_valid_experiment_file():
    """docs/configuration.md's TOML example, read as `run --config` reads it, names real components
    with valid options (a key after a `[table]` header would land in that table and be refused)."""
    from surrogate_nmpc.assembly import check_experiment
    from surrogate_nmpc.config import experiment_config, tomllib
    from surrogate_nmpc.plugins import load_registry

    (example, *_) = [
        m.group(2)
        for m in FENCE.finditer((ROOT / "docs" / "configuration.md").read_text())
        if m.group(1) == "toml"
    ]
    data = tomllib.loads(example)
    checked = check_experiment(experiment_config(data), load_registry())
    assert data["transcriber"] == "direct" and checked["backend"][1].tol == 1e-8


@pytest.mark.parametrize(
    ("doc", "heading", "example"),
    [
        ("configuration.md", "## The experiment file (TOML)", "experiment.toml"),
        ("benchmarks.md", "### Your own matrix", "cascade-matrix.toml"),
    ],
)
def test_the_example_files_are_the_examples_the_docs_show(doc, heading, example):
    """The README's `run --config` and `bench` lines run these files; the docs explain them: one text."""
    text = (ROOT / "docs" / doc).read_text(encoding="utf-8").split(heading, 1)[1]
    shown = text.split("```toml\n", 1)[1].split("```", 1)[0]
    assert (ROOT / "examples" / example).read_text(encoding="utf-8") == shown


def test_the_readme_python_snippet_runs_twice_and_a_refusal_names_the_keywords(tmp_path, monkeypatch):
    """A newcomer pastes it again: the second run replaces the first; without `overwrite` the refusal
    names the Python keywords, not the command-line flags."""
    import surrogate_nmpc as snmpc
    from surrogate_nmpc.errors import ExistingOutputError

    ((_, body),) = [p.values[:2] for p in blocks("python") if p.values[0].name == "README.md"]
    monkeypatch.chdir(tmp_path)
    code = compile(small_steps(body), "README.md snippet", "exec")
    for _ in range(2):
        exec(code, {"__name__": "__snippet__"})
    assert len((tmp_path / "runs" / "b1" / "steps.jsonl").read_text().splitlines()) == 2
    loop = snmpc.build({"plant": "b1"})
    with pytest.raises(ExistingOutputError) as refused:
        loop.run("runs/b1", n_steps=2)
    assert "overwrite=True" in str(refused.value) and "resume=True" in str(refused.value)
    assert "--" not in str(refused.value)
