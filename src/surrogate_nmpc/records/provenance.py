"""What produced a run: versions, the machine, the command line (a summary's `provenance`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

#: the distributions whose versions a summary records (those installed; none is imported to read it)
PROVENANCE_PACKAGES = ("numpy", "scipy", "torch", "casadi", "pyomo", "omlt", "onnxruntime", "cyipopt")


def _cpu_model() -> str | None:
    """The CPU's model name (Linux's /proc/cpuinfo, else `platform.processor()`)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def provenance(solver: dict | None = None) -> dict[str, Any]:
    """What produced a run: versions (library, Python, the installed numerical packages, Ipopt as the
    run's solver reported it), the machine and the command line. Versions are read with
    `importlib.metadata`, so no heavy module is imported for them."""
    import os
    import platform
    import sys
    from importlib import metadata

    from ..version import __version__

    packages = {}
    for name in PROVENANCE_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    solver = solver or {}
    return {
        "surrogate_nmpc": __version__,
        "python": platform.python_version(),
        "packages": packages,
        "ipopt": solver.get("ipopt_version"),
        "machine": {
            "platform": platform.platform(),
            "cores": os.cpu_count(),
            "cpu": _cpu_model(),
        },
        "command": list(sys.argv),
    }
