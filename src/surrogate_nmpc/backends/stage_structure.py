"""The stage structure of a transcribed NLP, as a stage-structured solver (fatrop) wants it.

The transcriber names each stage's states and controls (`Stages`); everything else is read from the
sparsity of the constraint Jacobian and the Lagrangian's Hessian: a variable of the step model's
own (a neuron of ECE-FS) joins the earliest stage its rows touch, a row that touches only stage k is
a path constraint of stage k, a row that reaches stage k+1 is a dynamics row of stage k and must
touch exactly one state of stage k+1 (x_{k+1} - F(x_k, u_k)). What cannot be put in that form is
refused in one line, naming the rows or variables, before the solver sees it: fatrop itself says
only "an exception was raised in the solver", or silently drops Hessian entries between stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

_NONE = np.iinfo(np.int64).max


@dataclass
class StageLayout:
    """The solver's order of variables and constraints, and fatrop's stage sizes (lists of N+1)."""

    variable_order: np.ndarray  # the builder's column of each solver variable, stage by stage
    row_order: np.ndarray  # the builder's row of each solver constraint, stage by stage
    nx: list[int]
    nu: list[int]
    ng: list[int]
    dynamics: np.ndarray  # solver rows of the dynamics, in the order of their next states ...
    next_states: np.ndarray  # ... and the solver column of the next state each one sets

    @property
    def N(self) -> int:  # noqa: N802  (fatrop's name)
        return len(self.nx) - 1


def _assign(n: int, stages) -> tuple[np.ndarray, np.ndarray]:
    stage, is_state = np.full(n, -1), np.zeros(n, dtype=bool)
    for k, (states, controls) in enumerate(zip(stages.states, stages.controls, strict=True)):
        for columns, state in ((states, True), (controls, False)):
            if (stage[columns] >= 0).any():
                raise ConfigError(f"stage {k}: a variable is declared in two stages")
            stage[columns], is_state[columns] = k, state
    return stage, is_state


def stage_layout(stages, n: int, m: int, jacobian: tuple[np.ndarray, np.ndarray], hessian) -> StageLayout:
    """The layout of an NLP of `n` variables and `m` constraints whose stages `stages` name by column
    (`Stages` of column indices), from the (rows, cols) of its constraint Jacobian and of its
    Hessian's nonzeros."""
    rows, cols = (np.asarray(a, dtype=np.int64) for a in jacobian)
    if (empty := np.setdiff1d(np.arange(m), rows)).size:
        raise ConfigError(f"constraint row {empty[0]} depends on no variable: it belongs to no stage")
    stage, is_state = _assign(n, stages)

    # a variable of the step model's own joins the first stage its rows touch, through other such
    # variables where need be (a deep network's later layers touch only the layer before them): the
    # least stage reachable, found by relaxing until nothing changes
    own = stage < 0
    reach = np.where(own, _NONE, stage)
    while True:
        row_first = np.full(m, _NONE)
        np.minimum.at(row_first, rows, reach[cols])
        joined = reach.copy()
        np.minimum.at(joined, cols, row_first[rows])
        joined = np.where(own, joined, stage)
        if np.array_equal(joined, reach):
            break
        reach = joined
    stage = np.where(reach < _NONE, reach, -1)
    if (loose := np.flatnonzero(stage < 0)).size:
        raise ConfigError(f"{loose.size} variables belong to no stage: no constraint ties them to one")

    lo, hi = np.full(m, _NONE), np.full(m, -1)
    np.minimum.at(lo, rows, stage[cols])
    np.maximum.at(hi, rows, stage[cols])
    if (far := np.flatnonzero(hi - lo > 1)).size:
        r = far[0]
        raise ConfigError(
            f"constraint row {r} couples stages {lo[r]} and {hi[r]}: not an optimal control problem"
        )
    reaching = hi[rows] > lo[rows]
    ahead = reaching & (stage[cols] == hi[rows])
    dynamic_rows = np.flatnonzero(hi > lo)
    per_row = np.bincount(rows[ahead], minlength=m)[dynamic_rows]
    if (per_row != 1).any() or not is_state[cols[ahead]].all():
        r = dynamic_rows[per_row != 1][0] if (per_row != 1).any() else rows[ahead][~is_state[cols[ahead]]][0]
        raise ConfigError(
            f"constraint row {r} (stage {lo[r]}) is not of the form x_{{k+1}} - F(x_k, u_k): it touches "
            "other variables of the next stage than one state (an implicit step: transcriber option "
            "stages = 'lifted')"
        )
    next_state = np.full(m, -1)
    next_state[rows[ahead]] = cols[ahead]

    h_rows, h_cols = (np.asarray(a, dtype=np.int64) for a in hessian)
    if (across := stage[h_rows] != stage[h_cols]).any():
        i, j = h_rows[across][0], h_cols[across][0]
        raise ConfigError(
            f"the objective or a constraint couples stages {stage[i]} and {stage[j]} in its second "
            f"derivatives (variables {i} and {j}): a stage's cost may touch only its own variables"
        )

    order, row_order, dynamics, next_states = [], [], [], []
    nx, nu, ng = [], [], []
    offset = 0  # solver rows so far
    for k, (states, controls) in enumerate(zip(stages.states, stages.controls, strict=True)):
        states, controls = np.asarray(states, dtype=np.int64), np.asarray(controls, dtype=np.int64)
        extra = np.flatnonzero((stage == k) & ~is_state)
        extra = extra[~np.isin(extra, controls)]
        order.extend([states, controls, extra])
        nx.append(states.size)
        nu.append(controls.size + extra.size)
        path = np.flatnonzero((lo == k) & (hi == k))
        ng.append(path.size)
        if k + 1 < len(stages.states):
            targets = np.asarray(stages.states[k + 1], dtype=np.int64)
            mine = np.flatnonzero((lo == k) & (hi == k + 1))
            position = {int(c): i for i, c in enumerate(targets)}
            if sorted(position.get(int(c), -1) for c in next_state[mine]) != list(range(targets.size)):
                raise ConfigError(
                    f"stage {k}: its dynamics rows set {mine.size} of the {targets.size} states of stage "
                    f"{k + 1}, each exactly once as x_{{k+1}} - F(x_k, u_k) wants"
                )
            mine = mine[np.argsort([position[int(c)] for c in next_state[mine]])]
            dynamics.append(offset + np.arange(mine.size))
            next_states.append(next_state[mine])
            row_order.append(mine)
            offset += mine.size
        row_order.append(path)
        offset += path.size
    variable_order = np.concatenate(order)
    if variable_order.size != n or np.unique(variable_order).size != n:
        raise ConfigError("the stages do not cover every variable exactly once")
    rows_ordered = np.concatenate(row_order)
    if rows_ordered.size != m:
        raise ConfigError("some constraint rows belong to no stage")
    solver_column = np.empty(n, dtype=np.int64)
    solver_column[variable_order] = np.arange(n)
    return StageLayout(
        variable_order=variable_order,
        row_order=rows_ordered,
        nx=nx,
        nu=nu,
        ng=ng,
        dynamics=np.concatenate(dynamics) if dynamics else np.empty(0, dtype=np.int64),
        next_states=solver_column[np.concatenate(next_states)]
        if next_states
        else np.empty(0, dtype=np.int64),
    )
