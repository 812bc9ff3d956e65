"""`surrogate-nmpc export`: a surrogate's network as an ONNX file: the form OMLT reads (scaled units,
with its bounds and scaling), checked with ONNX Runtime, or one graph in plant units that the `onnx`
surrogate reads back. Any network the library reads goes: its own (pinn, picnn) or a user's (onnx)."""

from __future__ import annotations

import argparse

from ..errors import ConfigError, UnavailablePluginError
from ..interfaces.component import modules_available
from ..paths import check_writable_file
from .surrogate_options import add_plant_options, add_surrogate_option, bound_surrogate
from .write_rule import add_overwrite

FORMS = ("omlt", "plant-units")


def add_parser(sub) -> None:
    ep = sub.add_parser(
        "export",
        help="write a surrogate's network as an ONNX file: --form omlt (default; float64, scaled units, a "
        "Gemm/activation chain OMLT reads, with its input bounds and scaling in OUT.onnx.bounds.json and "
        "OUT.onnx.scaling.json, checked with ONNX Runtime) or --form plant-units (one graph the onnx surrogate reads)",
        epilog="example:\n  surrogate-nmpc export b1 --surrogate onnx --model user.onnx --form plant-units --onnx plain.onnx",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ep.add_argument("plant", help="plant name, e.g. b1 or b2")
    ep.add_argument("--surrogate", required=True, help="pinn, picnn, or onnx (a user's network)")
    add_plant_options(ep)
    ep.add_argument("--model", help="model file (pinn, picnn: default the shipped one; onnx: its .onnx file)")
    add_surrogate_option(ep, "another option of the surrogate", "residual=true")
    ep.add_argument("--form", choices=FORMS, default="omlt", help="what the file is for (default omlt)")
    ep.add_argument("--onnx", required=True, help="output .onnx file")
    add_overwrite(ep, "replace the .onnx file and its sidecars if they exist")
    ep.set_defaults(func=export)


def export(args) -> int:
    from ..networks.onnx_writer import (
        BOUNDS_SUFFIX,
        SCALING_SUFFIX,
        export_onnx,
        export_paths,
        export_plant_units,
        max_difference,
    )

    if not modules_available("onnx"):
        raise UnavailablePluginError("export needs onnx: pip install 'surrogate-nmpc[onnx]'")
    onnx_path = check_writable_file(args.onnx, "--onnx")
    if args.form == "omlt":
        for sidecar in (f"{onnx_path}{BOUNDS_SUFFIX}", f"{onnx_path}{SCALING_SUFFIX}"):
            check_writable_file(sidecar, "--onnx")  # its name is longer than the graph's
        export_paths(onnx_path, args.overwrite)  # refused before the surrogate is loaded
    elif onnx_path.exists() and not args.overwrite:
        export_paths(onnx_path, False)
    plant, surrogate = bound_surrogate(args)
    if not callable(getattr(surrogate, "description", None)):
        raise ConfigError(
            f"export writes a network's layers; surrogate {surrogate.NAME!r} has no description()"
        )
    if args.form == "plant-units":
        path = export_plant_units(surrogate.description(), onnx_path, plant, overwrite=True)
        print(f"wrote {path} (plant units; read back as the same network by surrogate 'onnx')")
        return 0
    path = export_onnx(surrogate.description(), onnx_path, overwrite=True)
    wrote = f"wrote {path}, {path}{BOUNDS_SUFFIX} and {path}{SCALING_SUFFIX}"
    if not modules_available("onnxruntime"):
        print(f"{wrote} (not checked: onnxruntime is not installed)")
        return 0
    difference = max_difference(path, surrogate.predict, plant)
    print(
        f"{wrote}; ONNX Runtime matches the surrogate to {difference:.1e} "
        "(max abs in physical units through the scaling file, 1000 random points)"
    )
    return 0
