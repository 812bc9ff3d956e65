"""Run a bench: each combination in its own process (`processes`), with a time limit, resumable,
with progress, here (`--executor local`, `--jobs` at a time) or on a Dask cluster (`dask_executor`,
whose workers run them the same way and send their records back).

The runner adds `bench.json` to each combination's folder, saying how it ended; `--resume` relies on
it to skip what is finished and continue the rest. The bench holds the folder's `OutputLock`
throughout, so a second bench on it is refused.
"""

from __future__ import annotations

import importlib.util
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

from ..assembly import check_experiment
from ..config import experiment_config
from ..errors import ConfigError, ExistingOutputError, SurrogateNMPCError, UnavailablePluginError
from ..interrupts import interrupt_on_signals
from ..output_lock import LOCK_FILE, OutputLock
from ..paths import check_writable_dir
from ..progress import logger
from ..records.json_files import read_json, write_json
from ..status import CaseState
from .matrix import BenchCase
from .processes import OUTCOME_FILE, Workers, count_steps, default_memory_limit_mb

CASES_FILE = "cases.json"
#: states after which --resume leaves a combination alone ("time limit" and "memory limit" too, unless the limit grew)
FINAL_STATES = (CaseState.COMPLETED, CaseState.FAILED)


class Plan(NamedTuple):
    """What a bench does with a case: run its `steps`, or record `state` (unavailable, not applicable) and why."""

    steps: int | None
    state: CaseState | None = None
    reason: str = ""


def preflight(case: BenchCase, registry) -> Plan:
    """The case's closed-loop steps when it can run here; unavailable when a component it needs is
    unavailable here; not applicable when its surrogate's model was not made for its plant's
    configuration (a sweep of n_nodes past the grid the model was trained on). A case the matrix gets
    wrong (unknown name or option, incompatible parts, bad steps) is a ConfigError naming it, so that
    a bench refuses it before anything runs. Nothing is built but the plant and surrogate objects."""
    try:
        config = experiment_config(case.experiment)
        checked = check_experiment(config, registry)
        misfit = ""
        if "surrogate" in checked:
            (plant_entry, plant_options), (entry, options) = checked["plant"], checked["surrogate"]
            misfit = entry.cls(options).misfit(plant_entry.cls(plant_options))
    except UnavailablePluginError as exc:
        return Plan(None, CaseState.UNAVAILABLE, str(exc))
    except SurrogateNMPCError as exc:
        raise ConfigError(f"bench case {case.id!r}: {exc}") from None
    if misfit:
        return Plan(None, CaseState.NOT_APPLICABLE, misfit)
    return Plan(config.steps or checked["plant"][1].n_steps)


class Executor(NamedTuple):
    """Where the combinations run: `local` (processes of this machine), `dask:ADDRESS` (the workers
    of a running Dask scheduler) or `dask-local:N` (a Dask cluster of N worker processes here)."""

    kind: str  # "local", "dask" or "dask-local"
    address: str = ""
    n_workers: int = 0


LOCAL = Executor("local")
EXECUTOR_FORMS = "local, dask:ADDRESS or dask-local:N"


def parse_executor(text: str) -> Executor:
    """The `--executor` value, refused in one line when it is malformed or Dask is not installed."""
    kind, _, rest = text.partition(":")
    if kind == "local" and not rest:
        return LOCAL
    if kind == "dask" and rest.strip():
        executor = Executor("dask", address=rest.strip())
    elif kind == "dask-local" and rest.isdigit() and int(rest) >= 1:
        executor = Executor("dask-local", n_workers=int(rest))
    elif kind == "dask-local":
        raise ConfigError(f"--executor dask-local:N needs a number of workers N of at least 1 (got {text!r})")
    else:
        raise ConfigError(f"--executor must be {EXECUTOR_FORMS} (got {text!r})")
    if importlib.util.find_spec("distributed") is None:
        raise ConfigError(
            f"--executor {text} needs Dask's distributed scheduler: pip install 'surrogate-nmpc[dask]'"
        )
    return executor


def check_limits(
    jobs: int, time_limit_s: float | None, memory_limit_mb: float | None, executor: Executor = LOCAL
) -> None:
    """Refuse limits that would stop every combination at once (or, as 0 once did, mean no limit)."""
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1 (got {jobs})")
    if jobs != 1 and executor.kind != "local":
        raise ConfigError(
            f"--jobs is for --executor local; a Dask cluster runs one combination per worker (got --jobs {jobs})"
        )
    for flag, value in (("--time-limit", time_limit_s), ("--memory-limit", memory_limit_mb)):
        if value is not None and not value > 0:
            raise ConfigError(f"{flag} must be more than 0 (got {value:g}); leave it out for the default")


def _holds_results(out_dir: Path) -> bool:
    return any(path.name != LOCK_FILE for path in out_dir.iterdir())


def _refuse_other_files(out_dir: Path) -> None:
    """A folder that holds files but no bench's records (its `cases.json`) is someone else's: a
    bench neither writes beside them nor, with --overwrite, removes them."""
    if _holds_results(out_dir) and not (out_dir / CASES_FILE).exists():
        names = sorted(path.name for path in out_dir.iterdir() if path.name != LOCK_FILE)
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        raise ConfigError(
            f"--out {out_dir} holds files that are not a bench's ({shown}; no {CASES_FILE}): "
            "a bench writes into a new or empty folder or one it wrote; choose another --out"
        )


def _clear(out_dir: Path) -> None:
    """Remove a bench folder's results (its lock stays: this process holds it)."""
    for path in out_dir.iterdir():
        if path.name == LOCK_FILE:
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()


def finished_before(prior: dict | None, time_limit_s: float | None, memory_limit_mb: float | None) -> bool:
    """Whether --resume leaves a combination alone: it completed or failed, or a limit stopped it
    that is no larger now (a larger one runs it on from its last step)."""
    if prior is None:
        return False
    state = CaseState(prior["state"])
    if state is CaseState.TIME_LIMIT:
        return (time_limit_s or 0) <= (prior.get("time_limit_s") or 0)
    if state is CaseState.MEMORY_LIMIT:
        return (memory_limit_mb or 0) <= (prior.get("memory_limit_mb") or 0)
    return state in FINAL_STATES


def _merge_cases(out_dir: Path, cases: list[BenchCase]) -> None:
    """cases.json lists every case ever run into this folder (a resumed bench may select others)."""
    known = {c["id"]: c for c in read_json(out_dir / CASES_FILE) or []}
    for case in cases:
        known[case.id] = case.model_dump(mode="json")
    write_json(out_dir / CASES_FILE, list(known.values()))


def run_bench(
    cases: list[BenchCase],
    out_dir: str | Path,
    registry,
    *,
    resume: bool = False,
    overwrite: bool = False,
    jobs: int = 1,
    executor: str = "local",
    time_limit_s: float | None = None,
    kill_grace_s: float = 60.0,
    memory_limit_mb: float | None = None,
    progress: bool = True,
) -> dict[str, dict]:
    """Run `cases` into `out_dir` (one sub-folder each) on `executor` (see `parse_executor`); returns
    each case's outcome by id. `memory_limit_mb` (default `default_memory_limit_mb()` of the machine
    that runs the case) applies to each combination's process. A folder that holds results is
    continued with `resume`, or emptied first with `overwrite`, never written over otherwise.
    Everything the arguments and the matrix get wrong is refused before anything is written."""
    out_dir = check_writable_dir(out_dir, "--out")
    if resume and overwrite:
        raise ConfigError(
            "--resume continues the bench in --out and --overwrite replaces it: give one of them"
        )
    where = parse_executor(executor)
    check_limits(jobs, time_limit_s, memory_limit_mb, where)
    asked_mb = memory_limit_mb
    if memory_limit_mb is None:
        memory_limit_mb = default_memory_limit_mb()
    planned = [(case, preflight(case, registry)) for case in cases]
    with OutputLock(out_dir, "bench folder"), interrupt_on_signals():
        _refuse_other_files(out_dir)
        if not resume and _holds_results(out_dir):
            if not overwrite:
                raise ExistingOutputError(f"{out_dir} already holds bench results", resume="continue them")
            _clear(out_dir)
        with _cluster(where) as client:  # started (or reached) before anything is written
            _merge_cases(out_dir, cases)
            outcomes: dict[str, dict] = {}
            pending = _still_to_run(planned, out_dir, outcomes, resume, time_limit_s, memory_limit_mb)
            if progress:
                logger.info(
                    f"bench: {len(cases)} combinations into {out_dir}/{f' (resuming: {len(pending)} to run)' if resume else ''}"
                )
            bar = None
            if progress and pending:
                from ..progress import progress_bar

                bar = progress_bar(total=len(pending), unit="combination", desc="bench", dynamic_ncols=True)
            try:
                if client is None:
                    Workers(out_dir, outcomes, memory_limit_mb, bar).run(pending, jobs, kill_grace_s)
                else:
                    from .dask_executor import run_on_dask

                    run_on_dask(client, pending, out_dir, outcomes, asked_mb, kill_grace_s, bar)
            finally:
                if bar is not None:
                    bar.close()
    return outcomes


@contextmanager
def _cluster(where: Executor):
    """The Dask client of a dask executor (its cluster closed at the end), None for `local`."""
    if where.kind == "local":
        yield None
        return
    from .dask_executor import dask_client

    with dask_client(where.address, where.n_workers) as client:
        yield client


def _still_to_run(
    planned, out_dir: Path, outcomes: dict, resume: bool, time_limit_s, memory_limit_mb
) -> list[tuple]:
    """The (case, steps, time limit) left to run; the outcomes of the others (finished before, or
    unavailable here, or not applicable) go into `outcomes`, and those decided now into their folders too."""
    pending = []
    for case, plan in planned:
        case_dir = out_dir / case.id
        limit = time_limit_s or case.time_limit_s
        prior = read_json(case_dir / OUTCOME_FILE) if resume else None
        if finished_before(prior, limit, memory_limit_mb):
            outcomes[case.id] = prior
            continue
        case_dir.mkdir(exist_ok=True)
        if plan.steps is None:
            outcomes[case.id] = {
                "id": case.id,
                "state": plan.state,
                "message": plan.reason,
                "steps": count_steps(case_dir),
            }
            write_json(case_dir / OUTCOME_FILE, outcomes[case.id])
            continue
        pending.append((case, plan.steps, limit))
    return pending
