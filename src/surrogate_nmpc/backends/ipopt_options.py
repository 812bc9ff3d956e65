"""Ipopt settings shared by every Ipopt backend, so timings compare like with like."""

from __future__ import annotations

from typing import Literal, Union

from pydantic import Field

from ..interfaces.backend import SolveStatus
from ..interfaces.component import ComponentConfig


#: MUMPS ICNTL(7) codes by name
MUMPS_ORDERINGS = {"amd": 0, "amf": 2, "scotch": 3, "pord": 4, "metis": 5, "qamd": 6, "auto": 7}


class IpoptConfig(ComponentConfig):
    tol: float = Field(1e-8, gt=0, description="Ipopt `tol`")
    acceptable_tol: float = Field(1e-6, gt=0)
    max_iter: int = Field(3000, gt=0)
    linear_solver: Literal["mumps", "ma27", "ma57", "ma77", "ma86", "ma97", "pardiso", "spral"] = "mumps"
    mumps_ordering: Literal["auto", "amd", "amf", "scotch", "pord", "metis", "qamd"] = Field(
        "auto", description="MUMPS fill-reducing ordering (Ipopt `mumps_pivot_order`); qamd suits the dense "
        "per-step blocks of EFE, auto the sparse mechanistic problems"
    )
    print_level: int = Field(0, ge=0, le=12)
    max_wall_time: float | None = Field(None, gt=0, description="s; None = no limit")
    options: dict[str, Union[int, float, str]] = Field(
        default_factory=dict, description="any further Ipopt options, passed through unchanged"
    )

    def ipopt_options(self) -> dict[str, Union[int, float, str]]:
        """The options as Ipopt names them."""
        opts: dict[str, Union[int, float, str]] = {
            "tol": self.tol,
            "acceptable_tol": self.acceptable_tol,
            "max_iter": self.max_iter,
            "linear_solver": self.linear_solver,
            "print_level": self.print_level,
            "sb": "yes",
        }
        if self.mumps_ordering != "auto":
            opts["mumps_pivot_order"] = MUMPS_ORDERINGS[self.mumps_ordering]
        if self.max_wall_time is not None:
            opts["max_wall_time"] = self.max_wall_time
        opts.update(self.options)
        return opts


#: Ipopt's return-status names (as CasADi and cyipopt report them) mapped onto the library's statuses
IPOPT_STATUS = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITERATIONS,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
}


#: Ipopt's ApplicationReturnStatus codes (what cyipopt reports as `info["status"]`) by name
IPOPT_RETURN_CODES = {
    0: "Solve_Succeeded", 1: "Solved_To_Acceptable_Level", 2: "Infeasible_Problem_Detected",
    3: "Search_Direction_Becomes_Too_Small", 4: "Diverging_Iterates", 5: "User_Requested_Stop",
    6: "Feasible_Point_Found", -1: "Maximum_Iterations_Exceeded", -2: "Restoration_Failed",
    -3: "Error_In_Step_Computation", -4: "Maximum_CpuTime_Exceeded", -5: "Maximum_WallTime_Exceeded",
    -10: "Not_Enough_Degrees_Of_Freedom", -11: "Invalid_Problem_Definition", -12: "Invalid_Option",
    -13: "Invalid_Number_Detected", -100: "Unrecoverable_Exception", -101: "NonIpopt_Exception_Thrown",
    -102: "Insufficient_Memory", -199: "Internal_Error",
}
