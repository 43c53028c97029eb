"""AFRO toolkit: the Rust core (model specs, lowering to JAX, CLI) as a Python package.

    afro doctor                      # or: python -m afro doctor
    m = afro.Model("configs/models/mlp.toml")
    params = m.init(0)
    out = m.apply(params, {"x": x})  # jitted; m.fn is the raw callable for jax.grad / jax.vmap
    enc = afro.zoo("point_transformer", "points = 1024")  # the Rust model zoo
"""
from ._native import (EmaFn, GraphFn, InitFn, Model, TeacherEmaFn, TrainStepFn, copy_into_teacher, ema_update,
                      optimizer, run, teacher_ema, version, zoo)

__all__ = ["EmaFn", "GraphFn", "InitFn", "Model", "TeacherEmaFn", "TrainStepFn", "copy_into_teacher", "ema_update",
           "optimizer", "run", "teacher_ema", "version", "zoo"]
__version__ = version()
