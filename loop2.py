import sys

import numpy as np

sys.path.insert(0, "/work/main/examples")
import counterflow_plant

from surrogate_nmpc import build
from surrogate_nmpc.plugins import load_registry

reg = load_registry(extra_plugins=[counterflow_plant])
ys = {}
for tr, be in [
    ("direct", "casadi-ipopt"),
    ("direct", "pyomo-nl"),
    ("direct", "pyomo-cyipopt"),
    ({"name": "direct-dae", "options": {"eliminate_derivatives": False}}, "pyomo-cyipopt"),
]:
    recs = []
    try:
        build(
            {"plant": "hx-counterflow", "transcriber": tr, "backend": be, "plant_options": {}}
            if False
            else {
                "plant": {"name": "hx-counterflow", "options": {"n_nodes": 20}},
                "transcriber": tr,
                "backend": be,
            },
            reg,
        ).run(f"/tmp/rv/runs2/{be}-{str(tr)[:12]}", on_step=recs.append)
        ys[str(tr) + be] = np.array([r.y for r in recs]).ravel()
        print(tr, be, ys[str(tr) + be])
    except Exception as e:
        print(tr, be, type(e).__name__, e)
