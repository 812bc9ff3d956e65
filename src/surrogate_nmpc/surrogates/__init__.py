"""Surrogates: the built-in physics-informed FNN (`pinn`) and CNN (`picnn`), their training, files and
checks, and networks trained elsewhere (`onnx` files, torch modules through `from_torch`)."""

from .imported import from_torch

__all__ = ["from_torch"]
