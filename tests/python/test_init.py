"""Initialiser statistics on large parameters, and the names / shapes / counts of layer parameters."""
import functools
import math

import numpy as np
import pytest

import afro
from conftest import make_spec

FAN_IN, FAN_OUT = 256, 512
TRUNC2_STD = 0.8796256610342398  # std of a standard normal truncated to [-2, 2]


def init_of(layers, inputs, out, seed=0):
    m = afro.Model(make_spec(layers, inputs, out))
    return m, {k: np.asarray(v, np.float64) for k, v in m.init(seed).items()}


# Every raw initialiser case below is one parameter of ONE model, initialised once (one compile).
RAW_INITS = {
    "xavier": ({"kind": "xavier_uniform", "fan_in": FAN_IN, "fan_out": FAN_OUT}, (FAN_IN, FAN_OUT)),
    **{f"torch{f}": ({"kind": "torch_default", "fan_in": f}, (FAN_IN, FAN_OUT)) for f in (3, 256, 1000)},
    **{f"normal{s}": ({"kind": "normal", "std": s}, (FAN_IN, FAN_OUT)) for s in (0.02, 1.0)},
    **{f"trunc{s}": ({"kind": "truncated_normal", "std": s}, (FAN_IN, FAN_OUT)) for s in (0.02, 1.0)},
    **{f"uniform{lo}_{hi}": ({"kind": "uniform", "low": lo, "high": hi}, (FAN_IN, FAN_OUT))
       for lo, hi in ((-0.5, 1.5), (2.0, 3.0))},
    "zeros": ({"kind": "zeros"}, (7, 3)),
    "ones": ({"kind": "ones"}, (7, 3)),
    "constant": ({"kind": "constant", "value": -0.25}, (7, 3)),
}


@functools.lru_cache(maxsize=None)
def _raw_params():
    layers = [{"name": k.replace(".", "p").replace("-", "m"), "op": "param",
               "shape": [f"d{i}:{n}" for i, n in enumerate(shape)], "init": init}
              for k, (init, shape) in RAW_INITS.items()]
    m = afro.Model(make_spec(layers, {}, {l["name"]: l["name"] for l in layers}))
    raw = m.init(0)
    assert all(v.dtype == np.float32 for v in raw.values())
    return {k: np.asarray(raw[k.replace(".", "p").replace("-", "m")], np.float64) for k in RAW_INITS}


def param_init(init, shape=(FAN_IN, FAN_OUT)):
    for k, (i, s) in RAW_INITS.items():
        if i == init and s == shape:
            return _raw_params()[k]
    raise KeyError(f"add {init} {shape} to RAW_INITS")


def assert_uniform(w, bound, var_tol=0.05):
    assert w.max() <= bound and w.min() >= -bound
    assert w.max() > 0.99 * bound and w.min() < -0.99 * bound  # the bound is reached: not a narrower range
    assert abs(w.mean()) < 5 * bound / math.sqrt(3 * w.size)  # 5 standard errors of the mean
    assert abs(w.var() / (bound**2 / 3) - 1) < var_tol, (w.var(), bound**2 / 3)


# ----------------------------------------------------------------------------------------------------
# raw `param` initialisers
# ----------------------------------------------------------------------------------------------------


def test_xavier_uniform():
    w = param_init({"kind": "xavier_uniform", "fan_in": FAN_IN, "fan_out": FAN_OUT})
    assert_uniform(w, math.sqrt(6 / (FAN_IN + FAN_OUT)))


@pytest.mark.parametrize("fan_in", [3, 256, 1000])
def test_torch_default(fan_in):
    assert_uniform(param_init({"kind": "torch_default", "fan_in": fan_in}), 1 / math.sqrt(fan_in))


@pytest.mark.parametrize("std", [0.02, 1.0])
def test_normal(std):
    w = param_init({"kind": "normal", "std": std})
    assert abs(w.mean()) < 0.01 * std
    assert abs(w.std() / std - 1) < 0.05
    assert w.max() > 3.5 * std  # a real normal has tails beyond +-2 std (131072 samples)


@pytest.mark.parametrize("std", [0.02, 1.0])
def test_truncated_normal(std):
    w = param_init({"kind": "truncated_normal", "std": std})
    assert w.max() <= 2 * std * (1 + 1e-6) and w.min() >= -2 * std * (1 + 1e-6)
    assert w.max() > 1.99 * std and w.min() < -1.99 * std
    assert abs(w.mean()) < 0.01 * std
    assert abs(w.std() / (std * TRUNC2_STD) - 1) < 0.05, w.std() / std


@pytest.mark.parametrize("low,high", [(-0.5, 1.5), (2.0, 3.0)])
def test_uniform(low, high):
    w = param_init({"kind": "uniform", "low": low, "high": high})
    assert w.min() >= low and w.max() <= high
    assert w.min() < low + 0.01 * (high - low) and w.max() > high - 0.01 * (high - low)
    assert abs(w.mean() - (low + high) / 2) < 0.01 * (high - low)
    assert abs(w.var() / ((high - low) ** 2 / 12) - 1) < 0.05


@pytest.mark.parametrize("init,value", [({"kind": "zeros"}, 0.0), ({"kind": "ones"}, 1.0),
                                        ({"kind": "constant", "value": -0.25}, -0.25)])
def test_constant_inits(init, value):
    w = param_init(init, shape=(7, 3))
    assert w.shape == (7, 3)
    np.testing.assert_array_equal(w, np.full((7, 3), value))


def test_param_dtype():
    m = afro.Model(make_spec([{"name": "p", "op": "param", "shape": ["a:4"], "init": {"kind": "ones"},
                               "dtype": "bf16"}], {}, "p"))
    assert str(m.init(0)["p"].dtype) == "bfloat16"


def test_distinct_params_get_distinct_draws():
    layers = [{"name": n, "op": "param", "shape": ["a:64"], "init": {"kind": "normal", "std": 1.0}} for n in "pq"]
    m, p = init_of(layers, {}, {"p": "p", "q": "q"})
    assert not np.allclose(p["p"], p["q"])
    p1 = {k: np.asarray(v) for k, v in m.init(1).items()}
    assert not np.allclose(p["p"], p1["p"])


# ----------------------------------------------------------------------------------------------------
# layer initialisers
# ----------------------------------------------------------------------------------------------------


LINEAR_INITS = {"default": None, "torch": "torch", "xavier": "xavier", "normal": {"normal": {"std": 0.02}},
                "trunc": {"truncated_normal": {"std": 0.02}}, "zeros": "zeros"}


@functools.lru_cache(maxsize=None)
def _linear_params():
    layers = []
    for k, init in LINEAR_INITS.items():
        layer = {"name": f"fc_{k}", "op": "linear", "input": "x", "out": f"o:{FAN_OUT}"}
        if init is not None:
            layer["init"] = init
        layers.append(layer)
    return init_of(layers, {"x": ["batch:B", f"i:{FAN_IN}"]}, {l["name"]: l["name"] for l in layers})[1]


def linear_init(init):
    key = next(k for k, v in LINEAR_INITS.items() if v == init)
    p = _linear_params()
    w, b = p[f"fc_{key}.weight"], p[f"fc_{key}.bias"]
    assert w.shape == (FAN_IN, FAN_OUT) and b.shape == (FAN_OUT,)
    return w, b


@pytest.mark.parametrize("init", [None, "torch"], ids=["default", "torch"])
def test_linear_torch_init(init):
    w, b = linear_init(init)
    bound = 1 / math.sqrt(FAN_IN)
    assert_uniform(w, bound)
    assert_uniform(b, bound, var_tol=0.15)  # 512 samples only


def test_linear_xavier_init():
    w, b = linear_init("xavier")
    assert_uniform(w, math.sqrt(6 / (FAN_IN + FAN_OUT)))
    np.testing.assert_array_equal(b, 0.0)


def test_linear_normal_init():
    w, b = linear_init({"normal": {"std": 0.02}})
    assert abs(w.std() / 0.02 - 1) < 0.05 and abs(w.mean()) < 1e-3
    np.testing.assert_array_equal(b, 0.0)


def test_linear_truncated_normal_init():
    w, b = linear_init({"truncated_normal": {"std": 0.02}})
    assert np.abs(w).max() <= 0.04 * (1 + 1e-6)
    assert abs(w.std() / (0.02 * TRUNC2_STD) - 1) < 0.05
    np.testing.assert_array_equal(b, 0.0)


def test_linear_zeros_init():
    w, b = linear_init("zeros")
    np.testing.assert_array_equal(w, 0.0)
    np.testing.assert_array_equal(b, 0.0)


def test_conv_inits_use_pytorch_fans():
    # Conv1d weight [c_out, c_in, k]: fan_in = c_in * k. ConvTranspose1d weight [c_in, c_out, k]: fan_in = c_out * k.
    c_in, c_out, k = 64, 128, 5
    m, p = init_of([{"name": "conv", "op": "conv1d", "input": "x", "out": f"c:{c_out}", "kernel": k, "out_length": "l2"},
                    {"name": "up", "op": "conv_transpose1d", "input": "x", "out": f"u:{2 * c_out}", "kernel": k,
                     "out_length": "l3"}],
                   {"x": ["batch:B", f"ch:{c_in}", "len:16"]}, {"a": "conv", "b": "up"})
    assert p["conv.weight"].shape == (c_out, c_in, k) and p["conv.bias"].shape == (c_out,)
    assert p["up.weight"].shape == (c_in, 2 * c_out, k) and p["up.bias"].shape == (2 * c_out,)
    assert_uniform(p["conv.weight"], 1 / math.sqrt(c_in * k))
    assert_uniform(p["up.weight"], 1 / math.sqrt(2 * c_out * k))
    for name, fan in (("conv.bias", c_in * k), ("up.bias", 2 * c_out * k)):
        bias = p[name]
        assert np.abs(bias).max() <= 1 / math.sqrt(fan) and np.abs(bias).max() > 0.8 / math.sqrt(fan)


def test_norm_inits():
    m, p = init_of([{"name": "ln", "op": "layer_norm", "input": "x", "dim": "f"},
                    {"name": "gn", "op": "group_norm", "input": "x", "groups": 2}],
                   {"x": ["batch:B", "ch:4", "f:6"]}, {"a": "ln", "b": "gn"})
    np.testing.assert_array_equal(p["ln.weight"], np.ones(6))
    np.testing.assert_array_equal(p["ln.bias"], np.zeros(6))
    np.testing.assert_array_equal(p["gn.weight"], np.ones(4))
    np.testing.assert_array_equal(p["gn.bias"], np.zeros(4))


# ----------------------------------------------------------------------------------------------------
# names, shapes, counts
# ----------------------------------------------------------------------------------------------------


def test_mlp_param_names_and_counts():
    m = afro.Model(make_spec([{"name": "enc.net", "op": "mlp", "input": "x", "widths": ["h:8", "h:8", "o:2"]}],
                             {"x": ["batch:B", "feat:3"]}, "enc.net"))
    specs = m.param_specs()
    assert [(n, tuple(s)) for n, s, _ in specs] == [
        ("enc.net.0.weight", (3, 8)), ("enc.net.0.bias", (8,)),
        ("enc.net.2.weight", (8, 8)), ("enc.net.2.bias", (8,)),
        ("enc.net.4.weight", (8, 2)), ("enc.net.4.bias", (2,)),
    ]
    # 3*8 + 8 + 8*8 + 8 + 8*2 + 2
    assert m.param_count == 122
    params = m.init(0)
    assert sorted(params) == sorted(n for n, _, _ in specs)
    assert sum(int(np.prod(v.shape)) for v in params.values()) == 122
    # torch init: fan_in of each linear is its input width
    reprs = {n: r for n, _, r in specs}
    assert "fan_in: 3" in reprs["enc.net.0.weight"] and "fan_in: 8" in reprs["enc.net.4.bias"]


def test_attention_param_names_and_counts():
    e = 8
    m = afro.Model(make_spec([{"name": "blk.attn", "op": "self_attention", "input": "x", "heads": 2},
                              {"name": "blk.cross", "op": "cross_attention", "input": "x", "context": "c", "heads": 2}],
                             {"x": ["batch:B", "t:3", f"f:{e}"], "c": ["batch:B", "s:5", f"f:{e}"]},
                             {"a": "blk.attn", "b": "blk.cross"}))
    shapes = {n: tuple(s) for n, s, _ in m.param_specs()}
    assert shapes == {
        "blk.attn.qkv.weight": (e, 3 * e), "blk.attn.qkv.bias": (3 * e,),
        "blk.attn.proj.weight": (e, e), "blk.attn.proj.bias": (e,),
        "blk.cross.q.weight": (e, e), "blk.cross.q.bias": (e,),
        "blk.cross.k.weight": (e, e), "blk.cross.k.bias": (e,),
        "blk.cross.v.weight": (e, e), "blk.cross.v.bias": (e,),
        "blk.cross.proj.weight": (e, e), "blk.cross.proj.bias": (e,),
    }
    assert m.param_count == (e * 3 * e + 3 * e + e * e + e) + 4 * (e * e + e)


def test_linear_without_bias_has_only_a_weight():
    m = afro.Model(make_spec([{"name": "fc", "op": "linear", "input": "x", "out": "o:4", "bias": False}],
                             {"x": ["batch:B", "feat:3"]}, "fc"))
    assert [n for n, _, _ in m.param_specs()] == ["fc.weight"]
    assert m.param_count == 12
