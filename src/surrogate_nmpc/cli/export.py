"""`surrogate-nmpc export`: a trained surrogate as an ONNX file (with its bounds and scaling), checked
with ONNX Runtime."""

from __future__ import annotations

import argparse

from ..errors import ConfigError, UnavailablePluginError
from ..interfaces.component import modules_available
from ..paths import check_writable_file
from ..surrogates.neural import NeuralSurrogate
from .surrogate_options import add_plant_options, bound_surrogate
from .write_rule import add_overwrite


def add_parser(sub) -> None:
    ep = sub.add_parser(
        "export",
        help="write a surrogate as an ONNX file (float64, scaled units) that OMLT reads, with its "
        "input bounds and scaling in OUT.onnx.bounds.json and OUT.onnx.scaling.json, and check it with ONNX Runtime",
        epilog="example: surrogate-nmpc export b1 --surrogate pinn --onnx b1-pinn.onnx",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ep.add_argument("plant", help="plant name, e.g. b1 or b2")
    ep.add_argument("--surrogate", required=True, help="pinn or picnn")
    add_plant_options(ep)
    ep.add_argument("--model", help="model file (default: the shipped one)")
    ep.add_argument("--onnx", required=True, help="output .onnx file")
    add_overwrite(ep, "replace the .onnx file and its sidecars if they exist")
    ep.set_defaults(func=export)


def export(args) -> int:
    from ..networks.onnx_writer import (
        BOUNDS_SUFFIX,
        SCALING_SUFFIX,
        export_onnx,
        export_paths,
        max_difference_to_torch,
    )

    if not modules_available("onnx"):
        raise UnavailablePluginError("export needs onnx: pip install 'surrogate-nmpc[onnx]'")
    onnx_path = check_writable_file(args.onnx, "--onnx")
    for sidecar in (f"{onnx_path}{BOUNDS_SUFFIX}", f"{onnx_path}{SCALING_SUFFIX}"):
        check_writable_file(sidecar, "--onnx")  # its name is longer than the graph's
    export_paths(onnx_path, args.overwrite)  # refused before the surrogate is loaded
    plant, surrogate = bound_surrogate(args)
    if not isinstance(surrogate, NeuralSurrogate):
        raise ConfigError(
            f"export writes the networks this library trains (pinn, picnn); surrogate {surrogate.NAME!r} is not one"
        )
    path = export_onnx(surrogate.description(), onnx_path, overwrite=True)
    wrote = f"wrote {path}, {path}{BOUNDS_SUFFIX} and {path}{SCALING_SUFFIX}"
    if not modules_available("onnxruntime"):
        print(f"{wrote} (not checked: onnxruntime is not installed)")
        return 0
    difference = max_difference_to_torch(path, surrogate.network, plant)
    print(
        f"{wrote}; ONNX Runtime matches torch to {difference:.1e} "
        "(max abs in physical units through the scaling file, 1000 random points)"
    )
    return 0
