"""Numerics that know no component: one-step solvers over a plant's physics and sparsity helpers.

Nothing here imports `interfaces` or an implementation, so every layer, the interfaces included,
can use it.
"""
