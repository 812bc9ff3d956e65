"""Test-only components for tests/test_bench.py, whose bench workers load them as a plugin (a
folder with this module and a `*.dist-info` on PYTHONPATH): solves that take a known time, wait
on a file, or hold memory, so that time limits, interrupts and memory limits hit for certain.

`test-gated` is a shooting solver that solves nothing: it returns the initial point as optimal.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from pydantic import Field

from surrogate_nmpc import ComponentConfig, ShootingBackend, SolveResult, SolveStatus, hookimpl


class GatedConfig(ComponentConfig):
    sleep_s: float = Field(0.0, description="every solve takes at least this long")
    free_solves: int | None = Field(
        None, description="solves of this process after this many wait until `release` exists"
    )
    release: str = ""
    hold_mb: int = Field(0, description="memory held (resident) from construction on")


class GatedBackend(ShootingBackend):
    NAME = "test-gated"
    Config = GatedConfig

    def __init__(self, config=None):
        super().__init__(config)
        self.solves = 0
        self.held = b"\x01" * (self.config.hold_mb * 2**20)

    def minimize(self, problem, initial):
        c = self.config
        start = time.perf_counter()
        if c.free_solves is not None and self.solves >= c.free_solves:
            while not Path(c.release).exists():
                time.sleep(0.05)
        time.sleep(c.sleep_s)
        self.solves += 1
        return SolveResult(
            status=SolveStatus.OPTIMAL,
            values={"v": np.asarray(initial, dtype=float)},
            objective=float(problem.objective(initial)),
            iterations=0,
            solve_time_s=time.perf_counter() - start,
        )


@hookimpl
def surrogate_nmpc_register_backends():
    return [GatedBackend]
