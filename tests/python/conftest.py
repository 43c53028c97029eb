"""Shared helpers for the afro Python tests.

`build(...)` turns a few layer tables (plain dicts) into a TOML model spec, lowers it with `afro.Model`,
and returns `(model, params, inputs)` with *non-trivial* random parameter values (never the initialiser's
zeros/ones) and random inputs of concrete sizes, so each op test can compare against its own reference.
"""
from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import warnings
from types import ModuleType
from typing import NamedTuple

import numpy as np
import pytest

import afro


def load_script(name: str) -> ModuleType:
    """scripts/NAME.py imported as a module (the scripts are not a package), for tests of its functions."""
    path = pathlib.Path(__file__).resolve().parents[2] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# CPU has no buffer donation; jax warns every time a donating function runs. That is expected here.
warnings.filterwarnings("ignore", message=".*[Dd]onat.*")


# ----------------------------------------------------------------------------------------------------
# TOML rendering
# ----------------------------------------------------------------------------------------------------


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot render {v} in TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot render {type(v)} in TOML")


def make_spec(layers, inputs, outputs, dims=None, name="t", extra="") -> str:
    """TOML text of a model.

    layers:  list of dicts, each with `name`, `op` and the op's fields.
    inputs:  dict name -> list of dim strings, or name -> (list of dim strings, dtype).
    outputs: dict output name -> value name (or a single value name, exported as `y`).
    dims:    example sizes of the symbols ([dims] table).
    """
    if isinstance(outputs, str):
        outputs = {"y": outputs}
    lines = ["[model]", f"name = {toml_value(name)}"]
    if dims:
        lines.append("[dims]")
        lines += [f"{k} = {v}" for k, v in dims.items()]
    for iname, decl in inputs.items():
        shape, dtype = (decl, "f32") if isinstance(decl, list) else decl
        lines += ["[[input]]", f"name = {toml_value(iname)}", f"shape = {toml_value(shape)}",
                  f"dtype = {toml_value(dtype)}"]
    for layer in layers:
        lines.append("[[layer]]")
        lines += [f"{k} = {toml_value(v)}" for k, v in layer.items()]
    lines.append("[outputs]")
    lines += [f"{k} = {toml_value(v)}" for k, v in outputs.items()]
    if extra:
        lines.append(extra)
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------
# Concrete shapes and random values
# ----------------------------------------------------------------------------------------------------


def concrete_shape(dim_strings, sizes) -> tuple:
    out = []
    for s in dim_strings:
        size = s.split(":", 1)[1] if ":" in s else s
        out.append(int(size) if size.isdigit() else int(sizes[size]))
    return tuple(out)


def random_params(model, seed=0, scale=0.5) -> dict:
    """Normal(0, scale) values for every parameter (float32), replacing the initialiser's values."""
    rng = np.random.default_rng(10_000 + seed)
    return {name: (scale * rng.standard_normal(shape)).astype(np.float32)
            for name, shape, _ in model.param_specs()}


class Built(NamedTuple):
    model: afro.Model
    params: dict
    inputs: dict


def build(layers, inputs, outputs, sizes=None, values=None, seed=0, param_scale=0.5, compute="f32",
          model_outputs=None, dims=None, positive=(), extra="") -> Built:
    """Lower a small spec and make (model, params, inputs).

    sizes:  concrete sizes of the symbols used by the inputs (default B=2).
    values: explicit input arrays (e.g. i32 indices), overriding the random ones.
    positive: names of float inputs drawn from U(0.5, 2.0) (for log, sqrt, pow, ...).
    """
    sizes = {"B": 2, **(sizes or {})}
    spec = make_spec(layers, inputs, outputs, dims=dims, extra=extra)
    model = afro.Model(spec, outputs=model_outputs, compute=compute)
    params = random_params(model, seed, param_scale)
    rng = np.random.default_rng(seed)
    xs = {}
    for iname, decl in inputs.items():
        shape, dtype = (decl, "f32") if isinstance(decl, list) else decl
        cshape = concrete_shape(shape, sizes)
        if values and iname in values:
            xs[iname] = values[iname]
        elif dtype == "i32":
            xs[iname] = rng.integers(0, 3, size=cshape).astype(np.int32)
        elif iname in positive:
            xs[iname] = rng.uniform(0.5, 2.0, size=cshape).astype(np.float32)
        else:
            xs[iname] = rng.standard_normal(cshape).astype(np.float32)
    return Built(model, params, xs)


def one_layer(op, input_shape, out="y", sizes=None, values=None, **fields) -> Built:
    """A model with one input `x` and one layer `y = op(x, **fields)`."""
    layer = {"name": out, "op": op, "input": "x", **fields}
    return build([layer], {"x": input_shape}, out, sizes=sizes, values=values)


# ----------------------------------------------------------------------------------------------------
# Comparisons
# ----------------------------------------------------------------------------------------------------


def rel_err(a, b) -> float:
    """max|a - b| / max(max|b|, 1e-6), computed in float64 (b is the reference)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, f"shape {a.shape} vs reference {b.shape}"
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-6)) if a.size else 0.0


def assert_close(a, b, tol=1e-6, what=""):
    err = rel_err(a, b)
    assert err < tol, f"{what} relative error {err:.3g} >= {tol:g}"


@pytest.fixture
def spec_builder():
    return build


# ----------------------------------------------------------------------------------------------------
# convolutions (PyTorch definitions, explicit sums over taps; the op tests and the U-Net reference use them)
# ----------------------------------------------------------------------------------------------------


def conv1d_ref(x, w, bias, stride, padding):
    """PyTorch's Conv1d in float64: x [n, c_in, len], w [c_out, c_in, k]."""
    n, c_in, length = x.shape
    c_out, _, k = w.shape
    l_out = (length + 2 * padding - k) // stride + 1
    y = np.zeros((n, c_out, l_out))
    for t in range(l_out):
        for j in range(k):
            pos = t * stride + j - padding
            if 0 <= pos < length:
                # y[n, o, t] += sum_c w[o, c, j] x[n, c, pos]
                y[:, :, t] += x[:, :, pos] @ w[:, :, j].T
    return y + bias[None, :, None]


def conv_transpose1d_ref(x, w, bias, stride, padding, output_padding):
    """PyTorch's ConvTranspose1d in float64: x [n, c_in, len], w [c_in, c_out, k]."""
    n, c_in, length = x.shape
    _, c_out, k = w.shape
    full = (length - 1) * stride + (k - 1) + output_padding + 1
    y = np.zeros((n, c_out, full))
    for i in range(length):
        for j in range(k):
            # input position i, tap j scatter to output position i*stride + j (before cropping `padding`)
            y[:, :, i * stride + j] += x[:, :, i] @ w[:, :, j]
    y = y[:, :, padding:full - padding]
    return y + bias[None, :, None]


# ----------------------------------------------------------------------------------------------------
# MuJoCo's OpenGL renderer in a subprocess (the GL backend is chosen when mujoco is imported)
# ----------------------------------------------------------------------------------------------------

# Prepended to each script: `opengl_renderer` exits 77 when this backend gives no OpenGL context, so the caller
# can tell "no context here" from a failure of the script itself.
OPENGL_PRELUDE = '''
import sys
import mujoco


def opengl_renderer(m, height, width):
    try:
        return mujoco.Renderer(m, height, width)
    except Exception as e:
        print(f"no OpenGL context: {e}", file=sys.stderr)
        sys.exit(77)
'''


def run_opengl_script(body: str, args: list[str], tmp_path) -> None:
    """Runs OPENGL_PRELUDE + `body` with `args` through EGL, or else OSMesa (Mesa's software drivers on a CPU
    machine), until one gives a context. Skips the calling test when neither does, unless AFRO_REQUIRE_GL is set
    (CI sets it once OSMesa is installed); any other failure of the script fails the test with its error."""
    import os
    import subprocess
    import sys

    script = tmp_path / "opengl_script.py"
    script.write_text(OPENGL_PRELUDE + body)
    reasons = []
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        try:
            run = subprocess.run([sys.executable, str(script), *args], env=env, capture_output=True, text=True,
                                 timeout=300)
        except subprocess.TimeoutExpired:
            reasons.append(f"{backend}: timed out")
            continue
        if run.returncode == 0:
            return
        assert run.returncode == 77, f"the OpenGL script failed under {backend}: {run.stderr}"
        reasons.append(f"{backend}: {(run.stderr.strip().splitlines() or ['(no output)'])[-1]}")
    message = "no OpenGL context here: " + "; ".join(reasons)
    if os.environ.get("AFRO_REQUIRE_GL"):
        pytest.fail(message)
    pytest.skip(message)
