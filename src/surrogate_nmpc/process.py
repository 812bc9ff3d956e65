"""Settings that hold for the whole process, made here and only here.

A component's `bind` or build never changes them behind its caller's back: the entry points say
when (`assembly.assemble` for a closed loop, the `train`, `validate-surrogate` and `export` commands).
"""

from __future__ import annotations


def set_torch_threads(threads: int | None) -> None:
    """torch's intra-op thread count for the whole process; None leaves torch's own choice (and torch unimported)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def component_torch_threads(component) -> int | None:
    """The `torch_threads` option of a component that has one (the built-in surrogates), else None."""
    return getattr(component.config, "torch_threads", None)
