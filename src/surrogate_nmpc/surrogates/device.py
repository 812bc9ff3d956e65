"""Where torch tensors live: the one check of a `device` option (training, EFE derivatives).

Imports torch inside the function only, so configuration stays torch-free until it is used.
"""

from __future__ import annotations

from ..errors import ConfigError


def torch_device(name: str):
    """The torch device named `name` ("cpu", "cuda", "cuda:1"), refused in one line if this torch cannot use it."""
    import torch

    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"device {name!r}: not a torch device (cpu or cuda)") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r}: this torch build has no CUDA device available")
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {name!r}: only cpu and cuda are supported")
    return device
