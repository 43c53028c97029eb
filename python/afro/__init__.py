"""AFRO toolkit: the Rust core (model specs, lowering to JAX, CLI) as a Python package.

    afro doctor                      # or: python -m afro doctor
    m = afro.Model("configs/models/mlp.toml")
    params = m.init(0)
    out = m.apply(params, {"x": x})  # jitted; m.fn is the raw callable for jax.grad / jax.vmap
"""
from ._native import EmaFn, GraphFn, InitFn, Model, TrainStepFn, ema_update, optimizer, run, version

__all__ = ["EmaFn", "GraphFn", "InitFn", "Model", "TrainStepFn", "ema_update", "optimizer", "run", "version"]
__version__ = version()
