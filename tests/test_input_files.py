"""Files a user names are read only when they are small regular UTF-8 files (`user_files`), model files
are checked for sane sizes before anything is allocated, and ONNX external data stays in the model's folder.
Every refusal is one line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from importlib.resources import files

import numpy as np
import pytest
from conftest import needs

from surrogate_nmpc.errors import ConfigError, ModelFileError, UnsupportedNetworkError
from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
from surrogate_nmpc.user_files import MAX_NESTING, read_json, read_toml

PLANT = IsothermalPFRPlant()
N_X, N_U = PLANT.n_states, PLANT.n_inputs


def cli_error(*argv: str) -> str:
    """The one line the CLI prints on stderr for argv (the timeout is a safety net against a hang)."""
    proc = subprocess.run(
        [sys.executable, "-m", "surrogate_nmpc.cli", *argv], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


@pytest.mark.parametrize(
    "make, expected",
    [
        (lambda tmp: "/dev/zero", "'/dev/zero' is a character device, not a regular file"),
        (lambda tmp: str(tmp), "is a folder, not a regular file"),
        (lambda tmp: _write(tmp / "binary.toml", b"\x89PNG\r\n\x1a\n\xff\xfe"), "is not UTF-8 text"),
        (lambda tmp: _write(tmp / "nul.toml", b"steps = 1\x00"), "is a binary file"),
        (lambda tmp: _write(tmp / "bad.toml", b"plant = [\n"), "is not valid TOML"),
        (
            lambda tmp: _write(tmp / "deep.toml", b"x = " + b"[" * 5000 + b"]" * 5000 + b"\n"),
            "levels are read",
        ),
    ],
)
def test_a_config_that_is_not_a_small_text_file_is_one_line(tmp_path, make, expected):
    line = cli_error("run", "b1", "--config", make(tmp_path))
    assert line.startswith("surrogate-nmpc: error: config file") and expected in line


def _write(path, data: bytes):
    path.write_bytes(data)
    return str(path)


def test_a_file_over_the_size_cap_is_refused_before_it_is_read(tmp_path):
    from surrogate_nmpc.user_files import read_text

    path = tmp_path / "big.toml"
    path.write_text("steps = 1\n" * 20)
    with pytest.raises(ConfigError, match=r"is 200 bytes, more than the 100 bytes read at most"):
        read_text(path, "config file", max_bytes=100)


@needs("matplotlib")
@pytest.mark.parametrize("source", ["fifo", "/dev/urandom"])
def test_a_fifo_or_a_device_as_ranges_is_refused_without_hanging(tmp_path, source):
    if source == "fifo":
        source = str(tmp_path / "ranges.fifo")
        os.mkfifo(source)  # nobody ever writes to it: opening it would block forever
    line = cli_error("train", "b1", "--surrogate", "pinn", "--ranges", source, "--out", str(tmp_path / "t"))
    kind = "a FIFO (named pipe)" if source.endswith("fifo") else "a character device"
    assert f"ranges file {source!r} is {kind}, not a regular file" in line


def test_deeply_nested_json_is_one_line(tmp_path):
    deep, shallow_enough = tmp_path / "deep.json", tmp_path / "nested.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)  # past Python's recursion limit
    shallow_enough.write_text("[" * (MAX_NESTING + 1) + "]" * (MAX_NESTING + 1))  # parses, too deep
    for path in (deep, shallow_enough):
        with pytest.raises(ModelFileError, match="levels") as refused:
            read_json(path, "model metadata", ModelFileError)
        assert len(str(refused.value).splitlines()) == 1
    assert read_toml(_write(tmp_path / "ok.toml", b"a = [[1]]\n"), "config file") == {"a": [[1]]}


# ---- model files ----------------------------------------------------------------------------
def shipped_copy(tmp_path, name="b1-pinn"):
    """A copy of a shipped model (metadata and weights) in tmp_path; returns the metadata's path."""
    models = files("surrogate_nmpc") / "models"
    for suffix in (".json", ".safetensors"):
        shutil.copyfile(str(models / f"{name}{suffix}"), tmp_path / f"{name}{suffix}")
    return tmp_path / f"{name}.json"


def bind_pinn(meta):
    from surrogate_nmpc.surrogates.neural import PINNSurrogate

    surrogate = PINNSurrogate(PINNSurrogate.Config(model=str(meta)))
    surrogate.bind(PLANT)
    return surrogate


@needs("torch", "safetensors")
@pytest.mark.parametrize(
    "change, expected",
    [
        # the weights' SHA-256 in the metadata still holds: only the architecture is a lie
        (
            lambda a: a.update(hidden_layers=100_000_000),
            "invalid architecture: Input should be less than or equal to 1000",
        ),
        (lambda a: a.update(width=[24] * 5 + [10**9]), "at most 1000 layers of at most 100000 each"),
        (lambda a: a.update(width=90_000), "parameters for this plant, more than the 100,000,000 allowed"),
        (lambda a: a.update(hidden_layers=5), "do not match the fnn architecture"),
    ],
)
def test_a_model_claiming_silly_sizes_is_refused_before_anything_is_allocated(tmp_path, change, expected):
    meta = shipped_copy(tmp_path)
    data = json.loads(meta.read_text())
    change(data["architecture"])
    meta.write_text(json.dumps(data))
    with pytest.raises(ModelFileError, match=expected.replace("(", r"\(")) as refused:
        bind_pinn(meta)
    assert len(str(refused.value).splitlines()) == 1


@needs("torch", "safetensors")
def test_a_deeply_nested_model_json_is_one_line(tmp_path):
    meta = shipped_copy(tmp_path)
    meta.write_text('{"format": ' + "[" * 50_000 + "]" * 50_000 + "}")
    with pytest.raises(ModelFileError, match="nests deeper than the parser can follow") as refused:
        bind_pinn(meta)
    assert len(str(refused.value).splitlines()) == 1


# ---- ONNX ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_onnx(tmp_path_factory):
    """A small float64 MLP for b1 exported by torch (the TorchScript exporter), and the module."""
    import torch

    torch.manual_seed(0)
    module = torch.nn.Sequential(torch.nn.Linear(N_X + N_U, 8), torch.nn.Tanh(), torch.nn.Linear(8, N_X))
    module = module.double().requires_grad_(False)
    path = tmp_path_factory.mktemp("onnx") / "net.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (torch.zeros(1, N_X + N_U, dtype=torch.float64),),
            str(path),
            dynamo=False,
            input_names=["v"],
            dynamic_axes={"v": {0: "batch"}},
        )
    return path, module


def with_external_data(source, folder):
    """The ONNX file saved again into `folder` with every tensor in `net.onnx.data` beside it."""
    import onnx

    model = onnx.load(str(source))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "net.onnx"
    onnx.save_model(
        model,
        str(path),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location="net.onnx.data",
        size_threshold=0,
    )
    return path


def onnx_bound(path):
    from surrogate_nmpc.surrogates.imported import OnnxSurrogate

    # an untrained network (its reading is what is tested): the check against the plant out of the way
    surrogate = OnnxSurrogate(OnnxSurrogate.Config(model=str(path), plant_tolerance=1e9))
    surrogate.bind(PLANT)
    return surrogate


def rewrite(path, change):
    """The graph at `path` (external data not loaded) changed by `change(model)` and written back."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    change(model)
    path.write_bytes(model.SerializeToString())


@needs("torch", "onnx")
def test_external_data_beside_the_model_is_read(small_onnx, tmp_path):
    import torch

    source, module = small_onnx
    path = with_external_data(source, tmp_path / "model")
    assert (tmp_path / "model" / "net.onnx.data").stat().st_size > 0
    surrogate = onnx_bound(path)
    rng = np.random.default_rng(1)
    lo, hi = PLANT.state_bounds()
    x = rng.uniform(lo, hi, (3, *PLANT.state_shape))
    u = rng.uniform(*PLANT.input_bounds(), (3, N_U))
    expected = module(torch.tensor(np.concatenate([x.reshape(3, -1), u], axis=1))).numpy().reshape(x.shape)
    np.testing.assert_allclose(surrogate.predict(x, u), expected, rtol=1e-9, atol=1e-12)


@needs("torch", "onnx")
@pytest.mark.parametrize("where", ["../x.data", "absolute", "sub/../../x.data"])
def test_external_data_outside_the_model_folder_is_refused(small_onnx, tmp_path, where):
    source, _ = small_onnx
    path = with_external_data(source, tmp_path / "model")
    outside = tmp_path / "x.data"
    shutil.copyfile(tmp_path / "model" / "net.onnx.data", outside)  # it exists: refused all the same
    location = str(outside) if where == "absolute" else where

    def relocate(model):
        for tensor in model.graph.initializer:
            for entry in tensor.external_data:
                if entry.key == "location":
                    entry.value = location

    rewrite(path, relocate)
    with pytest.raises(
        UnsupportedNetworkError, match="must be a relative path inside the model's folder"
    ) as refused:
        onnx_bound(path)
    assert len(str(refused.value).splitlines()) == 1


@needs("torch", "onnx")
def test_an_initializer_claiming_1e12_values_is_refused_before_it_is_allocated(small_onnx, tmp_path):
    source, _ = small_onnx
    path = tmp_path / "net.onnx"
    shutil.copyfile(source, path)

    def inflate(model):
        tensor = model.graph.initializer[0]
        del tensor.dims[:]
        tensor.dims.extend([1_000_000, 1_000_000])

    rewrite(path, inflate)
    with pytest.raises(
        UnsupportedNetworkError, match=r"claims dims \[1000000, 1000000\] \(1e\+12 values;"
    ) as refused:
        onnx_bound(path)
    assert len(str(refused.value).splitlines()) == 1


@needs("onnx")
def test_an_onnx_path_that_is_a_folder_or_a_device_is_one_line(tmp_path):
    for path, kind in ((tmp_path, "a folder"), ("/dev/zero", "a character device")):
        with pytest.raises(ModelFileError, match=f"is {kind}, not a regular file"):
            onnx_bound(path)
