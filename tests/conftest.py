import importlib.util
import json

import numpy as np
import pytest

from surrogate_nmpc.plugins import load_registry


def needs(*modules):
    """Skip marker for optional dependencies, with the missing module named."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    return pytest.mark.skipif(bool(missing), reason=f"needs {', '.join(missing)}")


@pytest.fixture(scope="session")
def registry():
    return load_registry()


def read_jsonl(path):
    with open(path, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh]


def steps_array(steps, key):
    return np.array([s[key] for s in steps], dtype=float)
