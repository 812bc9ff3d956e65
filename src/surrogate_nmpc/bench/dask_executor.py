"""Bench combinations run on a Dask cluster (`--executor dask:ADDRESS` or `dask-local:N`).

Each combination is one Dask task. On the worker it runs as on the local executor (the `worker`
module in a process of its own, with its time and memory limits) in a temporary folder that starts
from the records the client already holds for it (so `--resume` continues it), and the task returns
the records and the outcome; the client writes them into `--out/<case>`. Workers therefore need no
shared file system, only the library and the plugins that the cases use.

Timings stay honest with one combination per worker at a time: `dask-local` starts single-threaded
workers, and a connected scheduler's workers with more threads are warned about. A case whose
worker died is not run again: Dask's own retries are off (`retries=0`), and the rescheduling that
follows a worker's death (up to `distributed.scheduler.allowed-failures` times, and for every task
that worker held, begun or not) finds, for a case that had begun, the `Event` set at its start and
reports the crash instead of running it (with `allowed-failures` 0, Dask reports it: `KilledWorker`).
The crash is recorded, the other combinations go on, and `--resume` runs it again. On an interrupt
the tasks are told to stop (another `Event`); those that answer in time send back their records,
the rest are cancelled, and a `dask-local` cluster is closed.
"""

from __future__ import annotations

import signal
import socket
import tempfile
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

from distributed import Client, Event, LocalCluster, Variable, get_worker

from ..errors import ConfigError, first_line
from ..progress import logger
from ..records.json_files import write_json
from ..records.recorder import RESERVE_FILE
from ..safe_writes import write_bytes
from ..status import CaseState
from .matrix import BenchCase
from .processes import (
    OUTCOME_FILE,
    POLL_S,
    STOP_GRACE_S,
    Workers,
    announce,
    count_steps,
    default_memory_limit_mb,
    show_running,
)

#: how long the client waits for interrupted tasks to send their records before cancelling them
STOP_WAIT_S = STOP_GRACE_S + 20
#: how often a task asks the scheduler whether the bench asked it to stop
STOP_CHECK_S = 1.0


def _names(token: str) -> tuple[str, str]:
    """The bench's stop event and the topic its tasks report their steps on."""
    return f"surrogate-nmpc-stop-{token}", f"surrogate-nmpc-steps-{token}"


def _attempt_name(token: str, case_id: str) -> str:
    return f"surrogate-nmpc-attempt-{token}-{case_id}"


def _files(folder: Path) -> dict[str, bytes]:
    """A case folder's records (bench.json aside: each side writes its own), by relative path."""
    if not folder.is_dir():
        return {}
    return {
        str(path.relative_to(folder)): path.read_bytes()
        for path in sorted(folder.rglob("*"))
        if path.is_file() and path.name not in (OUTCOME_FILE, RESERVE_FILE)
    }


def _write_files(folder: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, data)


class _Stop(Exception):
    """The bench asked its tasks to stop."""


def run_case_on_worker(
    case: dict,
    n_steps: int,
    time_limit_s: float | None,
    memory_limit_mb: float | None,
    kill_grace_s: float,
    files: dict[str, bytes],
    token: str,
) -> dict | None:
    """The Dask task: one combination run into a temporary folder seeded with `files`; returns
    {"outcome", "files"}, or None when the bench had asked to stop before it began."""
    worker = get_worker()
    stop_name, topic = _names(token)
    stop = Event(stop_name)
    if stop.is_set():
        return None
    where = {"host": socket.gethostname(), "worker": worker.address}
    started, first = Event(_attempt_name(token, case["id"])), Variable(_attempt_name(token, case["id"]))
    if started.is_set():  # a retry: the worker of the first attempt died
        before = first.get()
        return {
            "files": None,
            "outcome": {
                **where,
                "message": f"its Dask worker {before['worker']} on {before['host']} died during the case",
            },
        }
    first.set(where)
    started.set()
    reported, checked = [-1], [time.monotonic()]

    def on_poll(running) -> None:
        for run in running:
            if (steps := count_steps(run.case_dir)) != reported[0]:
                reported[0] = steps
                worker.log_event(topic, {"id": case["id"], "steps": steps})
        if time.monotonic() - checked[0] > STOP_CHECK_S:
            checked[0] = time.monotonic()
            if stop.is_set():
                raise _Stop

    with tempfile.TemporaryDirectory(prefix="surrogate-nmpc-bench-") as tmp:
        case_dir = Path(tmp) / case["id"]
        case_dir.mkdir()
        _write_files(case_dir, files)
        outcomes: dict[str, dict] = {}
        limit_mb = memory_limit_mb or default_memory_limit_mb()
        try:
            Workers(Path(tmp), outcomes, limit_mb, None, on_poll).run(
                [(BenchCase.model_validate(case), n_steps, time_limit_s)], 1, kill_grace_s
            )
        except _Stop:
            pass  # the case was stopped and recorded as interrupted
        return {"outcome": {**outcomes[case["id"]], **where}, "files": _files(case_dir)}


@contextmanager
def dask_client(address: str, n_workers: int):
    """A client of the scheduler at `address`, or (no address) of a local cluster of `n_workers`
    started and closed here."""
    if address:
        try:
            client = Client(address)  # waits distributed.comm.timeouts.connect (30 s)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(
                f"--executor dask:{address}: no Dask scheduler answered there ({first_line(exc)})"
            ) from None
        with client:
            _check_workers(client, address)
            yield client
        return
    with (
        LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            memory_limit=0,  # the bench's own limit applies to each case's process
            preload=[__name__],  # dask_setup below
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def dask_setup(worker) -> None:
    """Run in each `dask-local` worker as it starts: the workers are in the bench's process group,
    so Ctrl-C in its terminal reaches them too and would kill them mid-case; they ignore it, and the
    bench stops their cases itself (and then closes them)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _check_workers(client: Client, address: str) -> None:
    workers = client.scheduler_info()["workers"]
    if not workers:
        logger.warning(f"the Dask scheduler at {address} has no workers yet: the cases wait for one")
    threaded = sorted(f"{name} ({w['nthreads']})" for name, w in workers.items() if w["nthreads"] > 1)
    if threaded:
        logger.warning(
            f"Dask workers with more than one thread run several cases at once, whose timings then "
            f"compete: {', '.join(threaded)}; start them with `dask worker --nthreads 1`"
        )


def run_on_dask(
    client: Client,
    pending: list[tuple],
    out_dir: Path,
    outcomes: dict,
    memory_limit_mb: float | None,
    kill_grace_s: float,
    bar,
) -> None:
    """Run the pending (case, steps, time limit) as Dask tasks and record each as it ends, in
    `outcomes` and in its folder (the records sent back, and its `bench.json`)."""
    token = uuid.uuid4().hex[:12]
    stop_name, topic = _names(token)
    steps: dict[str, int] = {}
    client.subscribe_topic(topic, lambda event: steps.__setitem__(event[1]["id"], event[1]["steps"]))
    running = {}
    try:
        for case, n_steps, limit in pending:
            future = client.submit(
                run_case_on_worker,
                case.model_dump(mode="json"),
                n_steps,
                limit,
                memory_limit_mb,
                kill_grace_s,
                _files(out_dir / case.id),
                token,
                key=f"bench-{case.id}-{token}",
                pure=False,
                retries=0,
            )
            running[future] = (case, n_steps, limit)
        while running:
            time.sleep(POLL_S)
            for future in [f for f in running if f.done()]:
                _record(future, *running.pop(future), out_dir, outcomes, bar)
            show_running(bar, [(c.id, steps[c.id], n) for c, n, _ in running.values() if c.id in steps])
    except BaseException:  # an interrupt, or a failure of the bench itself
        Event(stop_name, client=client).set()
        deadline = time.monotonic() + STOP_WAIT_S
        while running and time.monotonic() < deadline:
            time.sleep(POLL_S)
            for future in [f for f in running if f.done()]:
                _record(future, *running.pop(future), out_dir, outcomes, bar)
        client.cancel(list(running))
        raise
    finally:
        client.unsubscribe_topic(topic)
        Event(stop_name, client=client).clear()
        for case, _, _ in pending:
            Event(_attempt_name(token, case.id), client=client).clear()
            Variable(_attempt_name(token, case.id), client=client).delete()


def _record(future, case, n_steps, limit, out_dir: Path, outcomes: dict, bar) -> None:
    """A finished task's records into the case's folder; a task that failed (its worker died, the
    scheduler lost it) is recorded as crashed, with the reason, and the folder left as it was."""
    case_dir = out_dir / case.id
    if future.status == "finished":
        result = future.result()
    else:  # erred (KilledWorker, an exception in the task), or cancelled or lost by the scheduler
        exc = future.exception() if future.status == "error" else None
        reason = f"{type(exc).__name__}: {first_line(exc)}" if exc else f"the scheduler {future.status} it"
        result = {"files": None, "outcome": {"message": f"the Dask task failed: {reason}"}}
    if result is None:  # told to stop before it began
        return
    if result["files"] is not None:
        _write_files(case_dir, result["files"])
        outcome = result["outcome"]
    else:
        outcome = {
            "id": case.id,
            "state": CaseState.CRASHED,
            "exit_code": None,
            "steps": count_steps(case_dir),
            "n_steps": n_steps,
            "steps_this_run": 0,
            "time_limit_s": limit,
            "wall_s": None,
            **result["outcome"],
        }
    write_json(case_dir / OUTCOME_FILE, outcome)
    outcomes[case.id] = outcome
    announce(bar, outcome)
