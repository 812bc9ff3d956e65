"""Bench matrices: which combinations a bench runs, read from TOML (the built-in ones are TOML too).

    name = "my-plant"
    steps = 30                          # optional: fewer closed-loop steps than the plant's own
    time_limit_s = 600                  # optional: per combination, build included

    [[grid]]                            # every compatible combination of these lists
    plants = ["cstr-cascade"]
    embeddings = ["mechanistic"]
    backends = ["casadi-ipopt", "pyomo-cyipopt"]
    transcribers = ["direct", { name = "shooting", options = { derivatives = "exact" } }]

    [[sweep]]                           # the grid's combinations, once per value of one option
    parameter = "plant.options.prediction_horizon"   # <component>.options.<option>, any component
    values = [10, 20, 40]
    plants = ["b1"]                     # the combinations: the lists of a [[grid]]
    backends = ["casadi-ipopt"]

    [[case]]                            # one combination, with its own label and the paper's figures
    id = "b1-pinn-ece-fs-cold"
    variant = "cold start"
    plant = "b1"
    surrogate = "pinn"
    embedding = { name = "ece-fs", options = { initialize = false } }
    backend = "pyomo-cyipopt"
    paper = { avg_s = 1.180, first_s = 12.299, variables = 15120 }

A combination is identified by its `id` (its folder in the bench output); a case without one gets
one made of its component names and their short options (`derivatives=exact`): an option whose value
is long or a path (a model file) is left out, or, where entries of the same component in one grid list
differ in it, written as its position among them (`model.2`); a sweep's case adds `-<option>=<value>`
to its combination's id (`b1-mechanistic-casadi-ipopt-direct-prediction_horizon=20`); an id made twice
gets `-2`, `-3`. The full
options are in each case's `experiment` in `cases.json`. Ids and the matrix `name` (the default
output folder) must be single folder names: letters, digits, `-`, `_`, `.` and `=`, not `.` or `..`.

The baseline of each plant (the row that ratios refer to) is the case marked `baseline = true` (on a
`[[grid]]`: its first case of that plant), else its first mechanistic case with the `direct`
transcriber on the default backend (casadi-ipopt, or no backend named), else its first mechanistic
`direct` case, else its first mechanistic direct-transcription case of any transcriber.

In a matrix file, a relative surrogate `model` path is read from the matrix file's folder (the case
id keeps the path as written); built-in matrices use the shipped models.
"""

from __future__ import annotations

import itertools
import re
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
)
from pydantic_core import PydanticCustomError

from ..assembly import PREFERRED_BACKENDS, check_compatible, is_compatible
from ..config import ComponentChoice, describe_validation_error, load_config_file, tomllib, validate_options
from ..errors import ConfigError, IncompatibleCombinationError, UnknownPluginError
from ..registry import Registry

#: the built-in matrices of the reference study's Table 3; its rows against our fastest combinations; the scaling sweeps
PAPER_MATRICES = ("b1", "b2", "b3")
BUILTIN_MATRICES = (*PAPER_MATRICES, "fastest", "scaling-b1", "scaling-b2")
#: the components a sweep's dotted parameter may name (`plant.options.n_nodes`)
SWEPT_KINDS = ("plant", "surrogate", "embedding", "backend", "transcriber")
#: what a case id or matrix name may be made of: it becomes a folder (grid ids carry `option=value`)
FOLDER_CHARACTERS = "A-Za-z0-9_.=-"
FOLDER_NAME = re.compile(f"[{FOLDER_CHARACTERS}]+")
#: an option value longer than this (once made folder-safe) is not written into a generated id
ID_VALUE_CHARS = 20


def _choice(value):
    return {"name": value} if isinstance(value, str) else value


def _folder_name(value: str | None) -> str | None:
    """Ids and matrix names become folders: a path (`../x`, `/x`) would write outside the bench output."""
    if value is not None and (not FOLDER_NAME.fullmatch(value) or value in (".", "..")):
        raise PydanticCustomError(
            "folder_name", "must be one folder name: letters, digits, '-', '_', '.' and '=', not '.' or '..'"
        )
    return value


class PaperFigures(BaseModel):
    """The reference study's Table 3 numbers for a row (its machine, its software)."""

    model_config = ConfigDict(extra="forbid")

    avg_s: float
    first_s: float
    variables: int


class CaseSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str | None = None
    variant: str = Field("", description="what sets this row apart from others of its approach and model")
    baseline: bool = False
    paper: PaperFigures | None = None
    time_limit_s: float | None = Field(None, gt=0)
    plant: ComponentChoice
    surrogate: ComponentChoice | None = None
    embedding: ComponentChoice = ComponentChoice(name="mechanistic")
    backend: ComponentChoice | None = None
    transcriber: ComponentChoice = ComponentChoice(name="direct")

    _coerce = field_validator("plant", "surrogate", "embedding", "backend", "transcriber", mode="before")(
        classmethod(lambda cls, v: _choice(v))
    )
    _safe_id = field_validator("id")(classmethod(lambda cls, v: _folder_name(v)))


class GridSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    baseline: bool = Field(False, description="this grid's first case of each plant is that plant's baseline")
    plants: list[ComponentChoice]
    surrogates: list[ComponentChoice | None] = [None]
    embeddings: list[ComponentChoice] = [ComponentChoice(name="mechanistic")]
    backends: list[ComponentChoice]
    transcribers: list[ComponentChoice] = [ComponentChoice(name="direct")]

    _coerce = field_validator(
        "plants", "surrogates", "embeddings", "backends", "transcribers", mode="before"
    )(classmethod(lambda cls, v: [_choice(item) for item in v]))


class SweepSpec(GridSpec):
    """A grid whose every compatible combination runs once per value of one option (how the cost grows)."""

    parameter: str = Field(description="<component>.options.<option>, e.g. plant.options.prediction_horizon")
    values: list[Any] = Field(min_length=1)

    @field_validator("values")
    @classmethod
    def _scalars(cls, values):
        """A value becomes part of a case id and a point on a scaling figure: no tables or lists."""
        for value in values:
            if not isinstance(value, bool | int | float | str):
                raise PydanticCustomError("sweep_value", "each value must be a number, a string or a boolean")
        return values


class SweepPoint(BaseModel):
    """Where a case sits in its sweep: its combination's id, the dotted parameter and its value here;
    `also`: the points of other sweeps that are this very experiment (a value left out of their list)."""

    combination: str
    parameter: str
    value: bool | int | float | str
    also: list[SweepPoint] = []
    #: every component's options at this point, defaults filled in (`_share_points` compares them)
    _settings: dict = PrivateAttr(default_factory=dict)


class BenchMatrix(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    description: str = ""
    steps: int | None = Field(None, gt=0)
    time_limit_s: float | None = Field(None, gt=0)
    grid: list[GridSpec] = []
    sweep: list[SweepSpec] = []
    case: list[CaseSpec] = []

    _safe_name = field_validator("name")(classmethod(lambda cls, v: _folder_name(v)))
    #: the matrix file's folder, which relative model paths are read from (None: a built-in matrix)
    _folder: Path | None = PrivateAttr(None)


class BenchCase(BaseModel):
    """One combination to run: its experiment config and how the table labels it."""

    id: str
    plant: str
    approach: str
    model: str
    variant: str
    backend: str | None
    transcriber: str = "direct"
    experiment: dict[str, Any]
    paper: PaperFigures | None
    baseline: bool
    time_limit_s: float | None
    sweep: SweepPoint | None = None


def approach_label(embedding: str, transcriber: str) -> str:
    """The paper's name of a solution approach: direct transcription, shooting, ECE-FS, ECE-RS, EFE;
    and this library's condensed transcription."""
    if transcriber in ("shooting", "condensed"):
        return transcriber
    if embedding == "mechanistic":
        return "direct transcription"
    return embedding.upper() if embedding in ("ece-fs", "ece-rs", "efe") else embedding


def _safe(text: str) -> str:
    return re.sub(f"[^{FOLDER_CHARACTERS}]+", "_", text)


def _short_value(value) -> str | None:
    """An option value as it reads in an id, or None where it is too long for one (a path, a table)."""
    if isinstance(value, dict | list) or (
        isinstance(value, str) and re.search(r"[/\\]|\.[A-Za-z]\w*$", value)
    ):
        return None
    text = _safe(str(value))
    return text if len(text) <= ID_VALUE_CHARS else None


def _slug(choice: ComponentChoice | None, siblings: list[ComponentChoice | None] = ()) -> str:
    """A component's part of a generated id: its name and short options. A long option is left out,
    or where `siblings` (the entries of its grid list) of the same name differ in it, numbered."""
    if choice is None:
        return ""
    same = [c for c in siblings if c is not None and c.name == choice.name]
    parts = [choice.name]
    for key, value in sorted(choice.options.items()):
        short = _short_value(value)
        if short is not None:
            parts.append(f"{key}={short}")
            continue
        values = list(dict.fromkeys(repr(c.options.get(key)) for c in same))
        if len(values) > 1:
            parts.append(f"{key}.{values.index(repr(value)) + 1}")
    return _safe("-".join(parts))


def _case(spec: CaseSpec, matrix: BenchMatrix, generated_id: str, sweep: SweepPoint | None) -> BenchCase:
    experiment = {
        "plant": spec.plant.model_dump(),
        "embedding": spec.embedding.model_dump(),
        "transcriber": spec.transcriber.model_dump(),
    }
    if spec.surrogate is not None:
        experiment["surrogate"] = spec.surrogate.model_dump()
    if spec.backend is not None:
        experiment["backend"] = spec.backend.model_dump()
    if matrix.steps is not None:
        experiment["steps"] = matrix.steps
    return BenchCase(
        id=spec.id or generated_id,
        plant=spec.plant.name,
        approach=approach_label(spec.embedding.name, spec.transcriber.name),
        model=spec.surrogate.name.upper() if spec.surrogate else "mechanistic",
        variant=spec.variant,
        backend=spec.backend.name if spec.backend else None,
        transcriber=spec.transcriber.name,
        experiment=experiment,
        paper=spec.paper,
        baseline=spec.baseline,
        time_limit_s=spec.time_limit_s or matrix.time_limit_s,
        sweep=sweep,
    )


def expand(matrix: BenchMatrix, registry: Registry) -> list[BenchCase]:
    """The matrix's cases in order: explicit ones as written, grid ones where the combination is
    compatible, then sweep ones (each compatible combination at each value). A grid or sweep naming an
    unknown component, with no compatible combination at all, or a sweep whose parameter or value its
    combinations refuse, is an error naming the table."""
    # (spec, id made of its parts, grid it came from, its place in a sweep)
    specs: list[tuple[CaseSpec, str, GridSpec | None, SweepPoint | None]] = [
        (
            spec,
            _generated_id([spec.plant, spec.surrogate, spec.embedding, spec.backend, spec.transcriber]),
            None,
            None,
        )
        for spec in matrix.case
    ]
    for i, grid in enumerate(matrix.grid):
        for named, combination_id, _ in _compatible(
            grid, f"bench matrix {matrix.name!r}: grid.{i}", registry
        ):
            specs.append((CaseSpec(**named), combination_id, grid, None))
    curves = []  # each sweep's (combination, parameter, kind, option, settings, values), for `_share_points`
    for i, sweep in enumerate(matrix.sweep):
        where = f"bench matrix {matrix.name!r}: sweep.{i}"
        kind, option = _swept_option(sweep.parameter, where)
        for named, combination_id, classes in _compatible(sweep, where, registry):
            if kind not in named:
                raise ConfigError(f"{where}: {sweep.parameter}: combination {combination_id!r} has no {kind}")
            config_cls = classes[kind].Config
            if option not in config_cls.model_fields:
                raise ConfigError(
                    f"{where}: {sweep.parameter}: {kind} {named[kind].name!r} has no option {option!r} "
                    f"(its options: {', '.join(sorted(config_cls.model_fields)) or 'none'})"
                )
            curves.append(
                (combination_id, sweep.parameter, kind, option, _settings(named, classes), sweep.values)
            )
            for value in sweep.values:
                choice = ComponentChoice(
                    name=named[kind].name, options={**named[kind].options, option: value}
                )
                validate_options(config_cls, choice.options, f"{where}: {kind}.options")
                point = SweepPoint(combination=combination_id, parameter=sweep.parameter, value=value)
                case_id = f"{combination_id}-{_safe(option)}={_safe(str(value))}"
                specs.append((CaseSpec(**{**named, kind: choice}), case_id, sweep, point))
                point._settings = _settings({**named, kind: choice}, classes)
    explicit = [spec.id for spec, _, _, _ in specs if spec.id]
    duplicated = sorted(i for i in set(explicit) if explicit.count(i) > 1)
    if duplicated:
        raise ConfigError(
            f"bench matrix {matrix.name!r}: case ids used more than once: {', '.join(duplicated)}"
        )
    taken, cases = set(explicit), []
    for spec, generated, _, point in specs:
        if not spec.id:
            n, unique = 1, generated
            while unique in taken:
                n += 1
                unique = f"{generated}-{n}"
            generated = unique
            taken.add(generated)
        cases.append(_case(spec, matrix, generated, point))
    _share_points(curves, [point for _, _, _, point in specs if point is not None])
    for case in cases:
        _resolve_model_path(case.experiment, matrix._folder)
    _mark_baselines(matrix, cases, [grid for _, _, grid, _ in specs])
    return cases


def _settings(named: dict, classes: dict) -> dict:
    """Every component and all its options as it runs (defaults filled in): equal settings, one experiment."""
    return {
        kind: {
            "name": choice.name,
            **validate_options(classes[kind].Config, choice.options, kind).model_dump(mode="json"),
        }
        for kind, choice in named.items()
    }


def _share_points(curves: list[tuple], points: list[SweepPoint]) -> None:
    """A sweep's case that is another sweep's experiment at a value left out of that sweep's list
    (the grid sweep's default nodes, run by the horizon sweep at its default P) is that curve's point too."""
    for combination, parameter, kind, option, settings, values in curves:
        for point in points:
            if point.parameter == parameter or kind not in point._settings:
                continue
            value = point._settings[kind][option]
            at_value = {**settings, kind: {**settings[kind], option: value}}
            if value not in values and point._settings == at_value:
                point.also.append(SweepPoint(combination=combination, parameter=parameter, value=value))


def _compatible(grid: GridSpec, where: str, registry: Registry) -> list[tuple[dict, str, dict]]:
    """(components by kind, generated id, component classes by kind) of each compatible combination
    of a grid's (or sweep's) lists; an unknown component, or no compatible combination, is an error."""
    lists = [grid.plants, grid.surrogates, grid.embeddings, grid.backends, grid.transcribers]
    combinations = list(itertools.product(*lists))
    if not combinations:
        raise ConfigError(f"{where}: one of its lists is empty, so it has no combination")
    compatible = []
    for combination in combinations:
        plant, surrogate, embedding, backend, transcriber = combination
        named = {"plant": plant, "embedding": embedding, "backend": backend, "transcriber": transcriber}
        if surrogate is not None:
            named["surrogate"] = surrogate
        try:
            classes = {kind: registry.get(kind, choice.name).cls for kind, choice in named.items()}
        except UnknownPluginError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        if is_compatible(classes):
            compatible.append((named, _generated_id(combination, lists), classes))
    if not compatible:
        try:
            check_compatible(registry, classes)  # the last combination tried explains why
        except IncompatibleCombinationError as exc:
            raise ConfigError(f"{where}: none of its combinations is compatible, e.g. {exc}") from None
    return compatible


def _swept_option(parameter: str, where: str) -> tuple[str, str]:
    """(component kind, option name) of a sweep's dotted parameter, `plant.options.n_nodes`."""
    parts = parameter.split(".")
    if len(parts) != 3 or parts[0] not in SWEPT_KINDS or parts[1] != "options" or not parts[2]:
        raise ConfigError(
            f"{where}: parameter {parameter!r} must read <component>.options.<option> "
            f"(component one of {', '.join(SWEPT_KINDS)}), e.g. plant.options.prediction_horizon"
        )
    return parts[0], parts[2]


def _generated_id(parts, lists=None) -> str:
    lists = lists or [()] * len(parts)
    return "-".join(filter(None, (_slug(part, siblings) for part, siblings in zip(parts, lists))))


def _mark_baselines(matrix: BenchMatrix, cases: list[BenchCase], grids: list[GridSpec | None]) -> None:
    """One baseline per plant: the one marked (a grid's mark: its first case of the plant), else the
    first mechanistic `direct` case on the default backend (see the module's docstring)."""
    marked_grids = set()
    for case, grid in zip(cases, grids):
        if grid is not None and grid.baseline and (id(grid), case.plant) not in marked_grids:
            marked_grids.add((id(grid), case.plant))
            case.baseline = True
    for plant in dict.fromkeys(c.plant for c in cases):
        own = [c for c in cases if c.plant == plant]
        marked = [c.id for c in own if c.baseline]
        if len(marked) > 1:
            raise ConfigError(
                f"bench matrix {matrix.name!r}: plant {plant!r} has more than one baseline: {', '.join(marked)}"
            )
        if marked:
            continue
        mechanistic = [c for c in own if c.approach == "direct transcription" and c.model == "mechanistic"]
        direct = [c for c in mechanistic if c.transcriber == "direct"]
        default = [c for c in direct if c.backend in (None, PREFERRED_BACKENDS[0])]
        for choice in (default, direct, mechanistic):
            if choice:
                choice[0].baseline = True
                break


def _resolve_model_path(experiment: dict, folder: Path | None) -> None:
    """A relative surrogate `model` option made absolute from the matrix file's folder."""
    options = (experiment.get("surrogate") or {}).get("options") or {}
    model = options.get("model")
    if folder is not None and isinstance(model, str) and not Path(model).expanduser().is_absolute():
        options["model"] = str((folder / Path(model).expanduser()).resolve())


def matrix_from_dict(data: dict[str, Any], where: str) -> BenchMatrix:
    try:
        return BenchMatrix.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"bench matrix {where}: {describe_validation_error(exc)}") from None


def load_matrix(name_or_path: str) -> BenchMatrix:
    """A built-in matrix by name (b1, b2, b3, scaling-b1, scaling-b2) or a TOML file of the format above."""
    if name_or_path in BUILTIN_MATRICES:
        text = (
            resources.files(__package__)
            .joinpath("matrices", f"{name_or_path}.toml")
            .read_text(encoding="utf-8")
        )
        return matrix_from_dict(tomllib.loads(text), name_or_path)
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        raise ConfigError(
            f"unknown bench {name_or_path!r}: name a built-in benchmark ({', '.join(BUILTIN_MATRICES)}) or a TOML matrix file"
        )
    matrix = matrix_from_dict(load_config_file(path, "bench matrix"), str(path))
    matrix._folder = path.resolve().parent
    return matrix


#: what `bench NETWORK.onnx` runs a user's network in: every network embedding on each backend that
#: takes it, and single shooting, beside the plant's mechanistic baseline
NETWORK_EMBEDDINGS = ("efe", "ece-fs", "ece-rs")
NETWORK_BACKENDS = ("casadi-ipopt", "pyomo-cyipopt")


def network_matrix(model: str, plant: str, options: dict[str, Any] | None = None) -> BenchMatrix:
    """Every embedding on a user's ONNX network (surrogate `onnx`, `model` and its other `options`) for
    `plant`: the matrix of `surrogate-nmpc bench NETWORK.onnx --plant NAME`, named after the file. The
    model path is made absolute here, relative to the current folder as `run --config`'s is."""
    path = Path(model).expanduser()
    if not path.is_file():
        raise ConfigError(f"bench {model}: no such ONNX file")
    surrogate = {"name": "onnx", "options": {**(options or {}), "model": str(path.resolve())}}
    name = _safe(f"{plant}-{path.stem}") or plant
    return matrix_from_dict(
        {
            "name": name,
            "description": f"{path.name} in every embedding on plant {plant}, beside its mechanistic baseline",
            "case": [
                {
                    "id": f"{plant}-mechanistic-casadi-ipopt",
                    "baseline": True,
                    "plant": plant,
                    "backend": "casadi-ipopt",
                },
                {
                    "id": f"{plant}-onnx-efe-shooting",
                    "plant": plant,
                    "surrogate": surrogate,
                    "embedding": "efe",
                    "transcriber": {"name": "shooting", "options": {"derivatives": "exact"}},
                    "backend": "scipy-slsqp",
                },
            ],
            "grid": [
                {
                    "plants": [plant],
                    "surrogates": [surrogate],
                    "embeddings": list(NETWORK_EMBEDDINGS),
                    "backends": list(NETWORK_BACKENDS),
                }
            ],
        },
        f"for {model}",
    )


def select(cases: list[BenchCase], only: list[str] | None, skip: list[str] | None) -> list[BenchCase]:
    """Cases whose id matches any `only` pattern (shell-style, e.g. '*picnn*') and no `skip` pattern."""
    from fnmatch import fnmatchcase

    chosen = [c for c in cases if not only or any(fnmatchcase(c.id, p) for p in only)]
    chosen = [c for c in chosen if not skip or not any(fnmatchcase(c.id, p) for p in skip)]
    if not chosen:
        raise ConfigError(
            f"no bench case matches --only {only} / --skip {skip}; the cases are: {', '.join(c.id for c in cases)}"
        )
    return chosen
