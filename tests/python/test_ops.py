"""Every layer op against an independent float64 numpy rendering of its published formula.

The lowered graph runs in f32; references are computed in float64 from the definitions (explicit loops
over kernel taps, per-head attention loops, reshape-based GroupNorm, argsort top-k, ...), so the error
measured is the f32 rounding of the lowering (tolerance 1e-6 relative to max|reference| unless noted).
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_close, build, conv1d_ref, conv_transpose1d_ref, one_layer

F64 = np.float64


def f64(a):
    return np.asarray(a, dtype=F64)


def run(b, **kw):
    return b.model.apply(b.params, b.inputs, **kw)


# ----------------------------------------------------------------------------------------------------
# elementwise
# ----------------------------------------------------------------------------------------------------

_erf = np.vectorize(math.erf)


def _softplus(x):
    return np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0.0)


UNARY = {
    "neg": lambda x: -x,
    "exp": np.exp,
    "log": np.log,
    "sqrt": np.sqrt,
    "rsqrt": lambda x: 1.0 / np.sqrt(x),
    "abs": np.abs,
    "square": lambda x: x * x,
    "tanh": lambda x: (np.exp(2 * x) - 1) / (np.exp(2 * x) + 1),
    "sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x)),
    "sin": np.sin,
    "cos": np.cos,
    "relu": lambda x: np.where(x > 0, x, 0.0),
    "gelu": lambda x: 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0))),
    "gelu_tanh": lambda x: 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3))),
    "silu": lambda x: x / (1.0 + np.exp(-x)),
    "mish": lambda x: x * np.tanh(_softplus(x)),
    "softplus": _softplus,
}
POSITIVE_ONLY = {"log", "sqrt", "rsqrt"}


# The elementwise families are many small graphs; each family is lowered as ONE model with one output per
# case (compiled once per module), and each parametrized test checks its own output.


@functools.lru_cache(maxsize=None)
def _unary_model():
    layers = [{"name": op, "op": op, "input": "xp" if op in POSITIVE_ONLY else "x"} for op in sorted(UNARY)]
    b = build(layers, {"x": ["batch:B", "feat:5", "len:7"], "xp": ["batch:B", "feat:5", "len:7"]},
              {op: op for op in UNARY}, sizes={"B": 3}, positive={"xp"})
    b.inputs["x"] = b.inputs["x"] * 3.0  # cover the tails too (|x| up to ~10)
    return b, run(b)


@pytest.mark.parametrize("op", sorted(UNARY))
def test_unary(op):
    b, outs = _unary_model()
    x = b.inputs["xp" if op in POSITIVE_ONLY else "x"]
    out = outs[op]
    assert out.dtype == np.float32 and out.shape == x.shape
    assert_close(out, UNARY[op](f64(x)), what=op)


def test_gelu_variants_differ():
    # The exact and tanh GELU must really be two functions (not one lowering for both).
    x = np.linspace(-4, 4, 101, dtype=np.float32)
    outs = {}
    for op in ("gelu", "gelu_tanh"):
        b = build([{"name": "y", "op": op, "input": "x"}], {"x": ["n:101"]}, "y", values={"x": x})
        outs[op] = np.asarray(run(b)["y"])
    assert np.max(np.abs(outs["gelu"] - outs["gelu_tanh"])) > 1e-4


BINARY = {
    "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b,
    "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b,
    "pow": lambda a, b: np.exp(b * np.log(a)),
    "maximum": lambda a, b: np.where(a >= b, a, b),
    "minimum": lambda a, b: np.where(a <= b, a, b),
}


BSHAPES = {"same": ["batch:B", "r:3", "c:4"], "trailing": ["c:4"], "size1": ["r:3", "one:1"]}
POSITIVE_BINARY = {"div", "pow"}


@functools.lru_cache(maxsize=None)
def _binary_model():
    inputs = {"a": ["batch:B", "r:3", "c:4"], "ap": ["batch:B", "r:3", "c:4"]}
    for k, shape in BSHAPES.items():
        inputs[f"b_{k}"] = shape
        inputs[f"bp_{k}"] = shape
    layers = []
    for op in sorted(BINARY):
        p = "p" if op in POSITIVE_BINARY else ""
        layers += [{"name": f"{op}_{k}", "op": op, "inputs": [f"a{p}", f"b{p}_{k}"]} for k in BSHAPES]
    b = build(layers, inputs, {l["name"]: l["name"] for l in layers},
              positive={"ap"} | {f"bp_{k}" for k in BSHAPES})
    return b, run(b)


@pytest.mark.parametrize("op", sorted(BINARY))
@pytest.mark.parametrize("bshape", sorted(BSHAPES))
def test_binary(op, bshape):
    b, outs = _binary_model()
    p = "p" if op in POSITIVE_BINARY else ""
    a_, b_ = f64(b.inputs[f"a{p}"]), f64(b.inputs[f"b{p}_{bshape}"])
    out = outs[f"{op}_{bshape}"]
    assert out.shape == (2, 3, 4)
    assert_close(out, BINARY[op](a_, b_), what=op)


def test_binary_sub_is_ordered():
    b = build([{"name": "y", "op": "sub", "inputs": ["a", "b"]}], {"a": ["n:3"], "b": ["n:3"]}, "y",
              values={"a": np.array([5.0, 6.0, 7.0], np.float32), "b": np.array([1.0, 1.0, 2.0], np.float32)})
    np.testing.assert_array_equal(run(b)["y"], [4.0, 5.0, 5.0])


@pytest.mark.parametrize("op,by,ref", [("scale", -2.5, lambda x, c: x * c), ("shift", 0.75, lambda x, c: x + c)])
def test_scale_shift(op, by, ref):
    b = one_layer(op, ["batch:B", "feat:6"], by=by)
    assert_close(run(b)["y"], ref(f64(b.inputs["x"]), by))


# ----------------------------------------------------------------------------------------------------
# linear layers
# ----------------------------------------------------------------------------------------------------


def _linear(x, w, bias=None):
    # y[..., o] = sum_i x[..., i] W[i, o] + b[o], explicit sum over the input features.
    y = np.zeros(x.shape[:-1] + (w.shape[1],))
    for i in range(w.shape[0]):
        y += x[..., i:i + 1] * w[i]
    return y if bias is None else y + bias


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("xshape", [["batch:B", "feat:5"], ["batch:B", "tok:3", "feat:5"]], ids=["rank2", "rank3"])
def test_linear(bias, xshape):
    b = build([{"name": "enc.fc", "op": "linear", "input": "x", "out": "hidden:4", "bias": bias}],
              {"x": xshape}, "enc.fc")
    names = sorted(b.params)
    assert names == (["enc.fc.bias", "enc.fc.weight"] if bias else ["enc.fc.weight"])
    p = {k: f64(v) for k, v in b.params.items()}
    ref = _linear(f64(b.inputs["x"]), p["enc.fc.weight"], p.get("enc.fc.bias"))
    assert_close(run(b)["y"], ref)


ACTS = {k: UNARY[k] for k in ("relu", "gelu", "gelu_tanh", "silu", "mish", "tanh", "sigmoid")}


@functools.lru_cache(maxsize=None)
def _mlp_model():
    layers = [{"name": f"net_{a}_{int(f)}", "op": "mlp", "input": "x", "widths": ["h:6", "h:6", "o:3"],
               "activation": a, "final_activation": f} for a in sorted(ACTS) for f in (False, True)]
    b = build(layers, {"x": ["batch:B", "feat:4"]}, {l["name"]: l["name"] for l in layers}, sizes={"B": 5})
    return b, run(b)


@pytest.mark.parametrize("activation", sorted(ACTS))
@pytest.mark.parametrize("final_activation", [False, True])
def test_mlp(activation, final_activation):
    b, outs = _mlp_model()
    net = f"net_{activation}_{int(final_activation)}"
    p = {k: f64(v) for k, v in b.params.items()}
    assert [k for k in sorted(p) if k.startswith(net + ".")] == [f"{net}.{i}.{t}" for i in (0, 2, 4)
                                                                  for t in ("bias", "weight")]
    act = ACTS[activation]
    h = f64(b.inputs["x"])
    for i, idx in enumerate((0, 2, 4)):
        h = _linear(h, p[f"{net}.{idx}.weight"], p[f"{net}.{idx}.bias"])
        if i < 2 or final_activation:
            h = act(h)
    assert_close(outs[net], h, what=activation)


def test_mlp_default_activation_is_relu():
    b = build([{"name": "net", "op": "mlp", "input": "x", "widths": ["h:6", "o:3"]}],
              {"x": ["batch:B", "feat:4"]}, "net")
    p = {k: f64(v) for k, v in b.params.items()}
    h = np.maximum(_linear(f64(b.inputs["x"]), p["net.0.weight"], p["net.0.bias"]), 0.0)
    assert_close(run(b)["y"], _linear(h, p["net.2.weight"], p["net.2.bias"]))


# ----------------------------------------------------------------------------------------------------
# normalisation
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("affine", [True, False])
@pytest.mark.parametrize("dim,axis", [("feat", 2), ("tok", 1)])
@pytest.mark.parametrize("eps", [1e-5, 0.5])
def test_layer_norm(affine, dim, axis, eps):
    b = build([{"name": "ln", "op": "layer_norm", "input": "x", "dim": dim, "eps": eps, "affine": affine}],
              {"x": ["batch:B", "tok:5", "feat:8"]}, "ln", sizes={"B": 3})
    x = f64(b.inputs["x"]) * 2.0 + 0.5
    b.inputs["x"] = x.astype(np.float32)
    x = f64(b.inputs["x"])
    n = x.shape[axis]
    mean = x.sum(axis=axis, keepdims=True) / n
    var = ((x - mean) ** 2).sum(axis=axis, keepdims=True) / n  # biased, as PyTorch
    y = (x - mean) / np.sqrt(var + eps)
    if affine:
        assert sorted(b.params) == ["ln.bias", "ln.weight"]
        shape = [1, 1, 1]
        shape[axis] = n
        y = y * f64(b.params["ln.weight"]).reshape(shape) + f64(b.params["ln.bias"]).reshape(shape)
    else:
        assert b.params == {}
    assert_close(run(b)["y"], y)


@pytest.mark.parametrize("op,fields", [("layer_norm", {"dim": "len"}), ("group_norm", {"groups": 1})])
def test_norm_default_eps_is_1e5(op, fields):
    # Inputs with variance ~1e-5, where eps matters: the result must use eps = 1e-5 exactly.
    b = one_layer(op, ["ch:1", "len:8"], **fields)
    x = f64(b.inputs["x"]) * 3e-3
    b.inputs["x"] = x.astype(np.float32)
    x = f64(b.inputs["x"])
    w, bias = f64(b.params["y.weight"]), f64(b.params["y.bias"])
    shape = (1, -1) if op == "layer_norm" else (-1, 1)
    m, v = x.mean(), x.var()
    y = (x - m) / np.sqrt(v + 1e-5) * w.reshape(shape) + bias.reshape(shape)
    assert_close(run(b)["y"], y)
    wrong = (x - m) / np.sqrt(v + 1e-6) * w.reshape(shape) + bias.reshape(shape)
    assert not np.allclose(run(b)["y"], wrong, rtol=1e-3)


@pytest.mark.parametrize("groups", [1, 2, 3, 6])
@pytest.mark.parametrize("lead", [["batch:B"], []], ids=["batched", "unbatched"])
def test_group_norm(groups, lead):
    eps = 1e-5
    b = build([{"name": "gn", "op": "group_norm", "input": "x", "groups": groups, "eps": eps}],
              {"x": lead + ["ch:6", "len:7"]}, "gn", sizes={"B": 2})
    x = f64(b.inputs["x"]) * 3.0 - 1.0
    b.inputs["x"] = x.astype(np.float32)
    x = f64(b.inputs["x"])
    w, bias = f64(b.params["gn.weight"]), f64(b.params["gn.bias"])
    xb = x.reshape((-1, 6, 7))
    y = np.empty_like(xb)
    cpg = 6 // groups
    for n in range(xb.shape[0]):
        for g in range(groups):
            chunk = xb[n, g * cpg:(g + 1) * cpg, :]
            m = chunk.mean()
            v = ((chunk - m) ** 2).mean()
            y[n, g * cpg:(g + 1) * cpg, :] = (chunk - m) / np.sqrt(v + eps)
    y = y * w[None, :, None] + bias[None, :, None]
    assert_close(run(b)["y"], y.reshape(x.shape))


# ----------------------------------------------------------------------------------------------------
# convolutions (against conftest's PyTorch definitions, explicit sums over taps)
# ----------------------------------------------------------------------------------------------------


# XLA's conv sums the c_in*k products in its own order (for the transposed conv over a zero-dilated input),
# unlike the float64 reference; these small reductions still stay below 1e-6 (observed <= ~5e-7).
CONV_TOL = 1e-6


LEADS = {"batched": ["batch:B"], "unbatched": [], "rank4": ["batch:B", "grp:2"]}
CONV_CASES = [(3, 1, 0), (3, 2, 1), (5, 2, 2), (1, 1, 0), (4, 3, 0)]
CONVT_CASES = [(3, 1, 0, 0), (4, 2, 1, 0), (3, 2, 1, 1), (5, 3, 2, 2), (2, 2, 0, 1), (1, 1, 0, 0)]


def _case_name(prefix, case, lead):
    return prefix + "_" + "_".join(map(str, case)) + "_" + lead


@functools.lru_cache(maxsize=None)
def _conv_model(transpose):
    length = 6 if transpose else 11
    inputs = {f"x_{lead}": dims + ["ch:3", f"len:{length}"] for lead, dims in LEADS.items()}
    layers = []
    for case in CONVT_CASES if transpose else CONV_CASES:
        for lead in LEADS:
            layer = {"name": _case_name("conv", case, lead), "op": "conv_transpose1d" if transpose else "conv1d",
                     "input": f"x_{lead}", "out": "c:4" if transpose else "c:5", "kernel": case[0],
                     "stride": case[1], "padding": case[2], "out_length": "len2"}
            if transpose:
                layer["output_padding"] = case[3]
            layers.append(layer)
    b = build(layers, inputs, {l["name"]: l["name"] for l in layers}, sizes={"B": 2})
    return b, run(b)


@pytest.mark.parametrize("kernel,stride,padding", CONV_CASES)
@pytest.mark.parametrize("lead", sorted(LEADS))
def test_conv1d(kernel, stride, padding, lead):
    b, outs = _conv_model(False)
    length = 11
    l_out = (length + 2 * padding - kernel) // stride + 1
    name = _case_name("conv", (kernel, stride, padding), lead)
    w, bias = f64(b.params[f"{name}.weight"]), f64(b.params[f"{name}.bias"])
    assert w.shape == (5, 3, kernel) and bias.shape == (5,)
    x = f64(b.inputs[f"x_{lead}"])
    ref = conv1d_ref(x.reshape((-1, 3, length)), w, bias, stride, padding)
    out = outs[name]
    assert out.shape == x.shape[:-2] + (5, l_out)
    assert_close(out, ref.reshape(out.shape), CONV_TOL)


@pytest.mark.parametrize("kernel,stride,padding,output_padding", CONVT_CASES)
@pytest.mark.parametrize("lead", sorted(LEADS))
def test_conv_transpose1d(kernel, stride, padding, output_padding, lead):
    b, outs = _conv_model(True)
    length = 6
    l_out = (length - 1) * stride - 2 * padding + (kernel - 1) + output_padding + 1
    name = _case_name("conv", (kernel, stride, padding, output_padding), lead)
    w, bias = f64(b.params[f"{name}.weight"]), f64(b.params[f"{name}.bias"])
    assert w.shape == (3, 4, kernel) and bias.shape == (4,)
    x = f64(b.inputs[f"x_{lead}"])
    ref = conv_transpose1d_ref(x.reshape((-1, 3, length)), w, bias, stride, padding, output_padding)
    out = outs[name]
    assert out.shape == x.shape[:-2] + (4, l_out)
    assert_close(out, ref.reshape(out.shape), CONV_TOL)


def test_conv_transpose1d_padding_beyond_kernel():
    # PyTorch: ConvTranspose1d(3, 4, kernel_size=2, stride=3, padding=2) on length 6 -> (6-1)*3 - 4 + 1 + 1 = 13.
    b = build([{"name": "up", "op": "conv_transpose1d", "input": "x", "out": "c:4", "kernel": 2,
                "stride": 3, "padding": 2, "out_length": "len2"}], {"x": ["batch:B", "ch:3", "len:6"]}, "up")
    ref = conv_transpose1d_ref(f64(b.inputs["x"]), f64(b.params["up.weight"]), f64(b.params["up.bias"]), 3, 2, 0)
    assert ref.shape[-1] == 13
    assert b.model.param_specs()[0][1] == [3, 4, 2]  # the spec is accepted
    assert_close(run(b)["y"], ref, CONV_TOL)


# The lowering builds convolutions from K strided slices and one contraction (XLA's CPU convolution is slow
# when the sequence is not much longer than the kernel); these are the cases it must get right beyond the above.
@pytest.mark.parametrize("length,kernel,stride,padding", [(4, 5, 1, 2), (2, 5, 1, 2), (1, 3, 1, 1), (5, 5, 2, 0)])
def test_conv1d_on_sequences_near_the_kernel_length(length, kernel, stride, padding):
    b = build([{"name": "c", "op": "conv1d", "input": "x", "out": "c:4", "kernel": kernel, "stride": stride,
                "padding": padding, "out_length": "len2"}], {"x": ["batch:B", "ch:3", f"len:{length}"]}, "c")
    ref = conv1d_ref(f64(b.inputs["x"]), f64(b.params["c.weight"]), f64(b.params["c.bias"]), stride, padding)
    out = run(b)["y"]
    assert out.shape == ref.shape
    assert_close(out, ref, CONV_TOL)


@pytest.mark.parametrize("length,kernel,stride,padding,output_padding", [(1, 4, 2, 1, 0), (2, 5, 1, 2, 0), (2, 4, 2, 1, 1)])
def test_conv_transpose1d_on_short_sequences(length, kernel, stride, padding, output_padding):
    b = build([{"name": "c", "op": "conv_transpose1d", "input": "x", "out": "c:4", "kernel": kernel,
                "stride": stride, "padding": padding, "output_padding": output_padding, "out_length": "len2"}],
              {"x": ["batch:B", "ch:3", f"len:{length}"]}, "c")
    ref = conv_transpose1d_ref(f64(b.inputs["x"]), f64(b.params["c.weight"]), f64(b.params["c.bias"]), stride, padding,
                            output_padding)
    out = run(b)["y"]
    assert out.shape == ref.shape
    assert_close(out, ref, CONV_TOL)


# ----------------------------------------------------------------------------------------------------
# attention (explicit per-head loops)
# ----------------------------------------------------------------------------------------------------


def _softmax_rows(z):
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _attention(q, k, v, heads, causal=False):
    """q [N, Tq, E], k [N, Tk, E], v [N, Tk, Ev] -> [N, Tq, Ev]."""
    n, tq, e = q.shape
    tk, ev = k.shape[1], v.shape[2]
    d, dv = e // heads, ev // heads
    out = np.zeros((n, tq, ev))
    for b in range(n):
        for h in range(heads):
            qh = q[b, :, h * d:(h + 1) * d]
            kh = k[b, :, h * d:(h + 1) * d]
            vh = v[b, :, h * dv:(h + 1) * dv]
            logits = np.zeros((tq, tk))
            for i in range(tq):
                for j in range(tk):
                    logits[i, j] = np.dot(qh[i], kh[j]) / math.sqrt(d)
                    if causal and j > i:
                        logits[i, j] = -np.inf
            out[b, :, h * dv:(h + 1) * dv] = _softmax_rows(logits) @ vh
    return out


# The lowering's einsums and softmax (max-shifted, f32) sum the head dimension and the keys in another order
# than the loops here; with these sizes the error stays below 1e-6 (observed a few 1e-7).
ATT_TOL = 1e-6


ATT_KV = {"square": (5, 8), "rect": (3, 4)}  # (Tk, Ev); Tq = 5, E = 8


@functools.lru_cache(maxsize=None)
def _attention_model():
    inputs = {"q": ["batch:B", "tq:5", "e:8"]}
    for kv, (tk, ev) in ATT_KV.items():
        inputs[f"k_{kv}"] = ["batch:B", f"tk:{tk}", "e:8"]
        inputs[f"v_{kv}"] = ["batch:B", f"tk:{tk}", f"ev:{ev}"]
    layers = [{"name": f"att_{h}_{int(c)}_{kv}", "op": "attention", "q": "q", "k": f"k_{kv}", "v": f"v_{kv}",
               "heads": h, "causal": c} for h in (1, 2, 4) for c in (False, True) for kv in ATT_KV]
    b = build(layers, inputs, {l["name"]: l["name"] for l in layers}, sizes={"B": 2})
    for n in b.inputs:
        b.inputs[n] = b.inputs[n] * np.float32(1.5)
    return b, run(b)


@pytest.mark.parametrize("heads", [1, 2, 4])
@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("kv", sorted(ATT_KV))
def test_attention(heads, causal, kv):
    b, outs = _attention_model()
    q, k, v = (f64(b.inputs[n]) for n in ("q", f"k_{kv}", f"v_{kv}"))
    out = outs[f"att_{heads}_{int(causal)}_{kv}"]
    assert out.shape == (2, 5, ATT_KV[kv][1])
    assert_close(out, _attention(q, k, v, heads, causal), ATT_TOL)


def test_attention_causal_first_query_sees_only_first_key():
    b = build([{"name": "att", "op": "attention", "q": "x", "k": "x", "v": "x", "heads": 2, "causal": True}],
              {"x": ["batch:B", "t:4", "e:4"]}, "att")
    out = np.asarray(run(b)["y"])
    np.testing.assert_allclose(out[:, 0, :], b.inputs["x"][:, 0, :], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("heads", [1, 2, 3])
@pytest.mark.parametrize("lead", [["batch:B"], []], ids=["batched", "unbatched"])
def test_self_attention(heads, lead):
    e = 6
    b = build([{"name": "blk.attn", "op": "self_attention", "input": "x", "heads": heads}],
              {"x": lead + ["seq:4", f"feat:{e}"]}, "blk.attn", sizes={"B": 2})
    assert sorted(b.params) == ["blk.attn.proj.bias", "blk.attn.proj.weight",
                                "blk.attn.qkv.bias", "blk.attn.qkv.weight"]
    p = {k: f64(v) for k, v in b.params.items()}
    assert p["blk.attn.qkv.weight"].shape == (e, 3 * e)
    x = f64(b.inputs["x"]).reshape((-1, 4, e))
    qkv = _linear(x, p["blk.attn.qkv.weight"], p["blk.attn.qkv.bias"])
    q, k, v = qkv[..., :e], qkv[..., e:2 * e], qkv[..., 2 * e:]
    att = _attention(q, k, v, heads)
    ref = _linear(att, p["blk.attn.proj.weight"], p["blk.attn.proj.bias"])
    out = run(b)["y"]
    assert out.shape == b.inputs["x"].shape
    assert_close(out, ref.reshape(out.shape), ATT_TOL)


@pytest.mark.parametrize("heads", [1, 2])
def test_cross_attention(heads):
    b = build([{"name": "xa", "op": "cross_attention", "input": "x", "context": "c", "heads": heads}],
              {"x": ["batch:B", "tq:3", "feat:4"], "c": ["batch:B", "tk:5", "feat:4"]}, "xa", sizes={"B": 2})
    assert sorted(b.params) == sorted([f"xa.{l}.{t}" for l in ("q", "k", "v", "proj") for t in ("weight", "bias")])
    p = {k: f64(v) for k, v in b.params.items()}
    x, c = f64(b.inputs["x"]), f64(b.inputs["c"])
    q = _linear(x, p["xa.q.weight"], p["xa.q.bias"])
    k = _linear(c, p["xa.k.weight"], p["xa.k.bias"])
    v = _linear(c, p["xa.v.weight"], p["xa.v.bias"])
    ref = _linear(_attention(q, k, v, heads), p["xa.proj.weight"], p["xa.proj.bias"])
    out = run(b)["y"]
    assert out.shape == (2, 3, 4)
    assert_close(out, ref, ATT_TOL)


# ----------------------------------------------------------------------------------------------------
# parameters, contractions, reductions
# ----------------------------------------------------------------------------------------------------


def test_param_is_its_own_value():
    b = build([{"name": "enc.table", "op": "param", "shape": ["a:3", "b:2"], "init": {"kind": "normal", "std": 0.1}},
               {"name": "y", "op": "add", "inputs": ["x", "enc.table"]}],
              {"x": ["batch:B", "a:3", "b:2"]}, {"y": "y", "table": "enc.table"})
    assert list(b.params) == ["enc.table"]
    out = run(b)
    np.testing.assert_array_equal(out["table"], b.params["enc.table"])
    assert_close(out["y"], f64(b.inputs["x"]) + f64(b.params["enc.table"]))


@pytest.mark.parametrize("ashape", [["m:4", "k:5"], ["batch:B", "m:4", "k:5"]], ids=["rank2", "rank3"])
def test_matmul(ashape):
    b = build([{"name": "w", "op": "param", "shape": ["k:5", "n:3"], "init": {"kind": "zeros"}},
               {"name": "y", "op": "matmul", "inputs": ["a", "w"]}], {"a": ashape}, "y")
    a, w = f64(b.inputs["a"]), f64(b.params["w"])
    ref = np.zeros(a.shape[:-1] + (3,))
    for kk in range(5):
        ref += a[..., kk:kk + 1] * w[kk]
    assert_close(run(b)["y"], ref)


@pytest.mark.parametrize("out,ref", [
    (["i", "j"], lambda a, b: np.array([[sum(a[i, k, l] * b[k, l, j] for k in range(3) for l in range(2))
                                         for j in range(4)] for i in range(5)])),
    (["j", "i"], lambda a, b: np.array([[sum(a[i, k, l] * b[k, l, j] for k in range(3) for l in range(2))
                                         for i in range(5)] for j in range(4)])),
    (["i", "l", "j"], lambda a, b: np.array([[[sum(a[i, k, l] * b[k, l, j] for k in range(3))
                                               for j in range(4)] for l in range(2)] for i in range(5)])),
    (["k"], lambda a, b: np.array([sum(a[i, k, l] * b[k, l, j] for i in range(5) for l in range(2)
                                       for j in range(4)) for k in range(3)])),
], ids=["ij", "ji", "ilj", "k"])
def test_einsum(out, ref):
    b = build([{"name": "y", "op": "einsum", "inputs": ["a", "b"], "out": out}],
              {"a": ["i:5", "k:3", "l:2"], "b": ["k:3", "l:2", "j:4"]}, "y")
    assert_close(run(b)["y"], ref(f64(b.inputs["a"]), f64(b.inputs["b"])))


def _var(x, axes, ddof):
    n = np.prod([x.shape[a] for a in axes])
    m = x.sum(axis=axes, keepdims=True) / n
    return ((x - m) ** 2).sum(axis=axes) / (n - ddof)


REDUCE = {
    "sum": lambda x, ax, ddof: x.sum(axis=ax),
    "mean": lambda x, ax, ddof: x.sum(axis=ax) / np.prod([x.shape[a] for a in ax]),
    "max": lambda x, ax, ddof: x.max(axis=ax),
    "min": lambda x, ax, ddof: x.min(axis=ax),
    "var": _var,
}


REDUCE_KINDS = [(k, 0) for k in sorted(REDUCE)] + [("var", 1)]
REDUCE_DIMS = [(["b"], (1,)), (["a", "c"], (0, 2)), (["a", "b", "c"], (0, 1, 2))]


@functools.lru_cache(maxsize=None)
def _reduce_model():
    layers = []
    for kind, ddof in REDUCE_KINDS:
        for dims, _ in REDUCE_DIMS:
            layer = {"name": f"{kind}{ddof}_{''.join(dims)}", "op": "reduce", "input": "x", "kind": kind, "dims": dims}
            if kind == "var":
                layer["ddof"] = ddof
            layers.append(layer)
    b = build(layers, {"x": ["a:3", "b:4", "c:5"]}, {l["name"]: l["name"] for l in layers})
    return b, run(b)


@pytest.mark.parametrize("kind,ddof", REDUCE_KINDS)
@pytest.mark.parametrize("dims,axes", REDUCE_DIMS)
def test_reduce(kind, dims, axes, ddof):
    b, outs = _reduce_model()
    out = outs[f"{kind}{ddof}_{''.join(dims)}"]
    ref = REDUCE[kind](f64(b.inputs["x"]), axes, ddof)
    assert out.shape == np.shape(ref)
    assert_close(out, ref, what=kind)


@pytest.mark.parametrize("dim,axis", [("c", 2), ("a", 0), ("b", 1)])
def test_softmax(dim, axis):
    b = one_layer("softmax", ["a:3", "b:4", "c:5"], dim=dim)
    x = f64(b.inputs["x"]) * 4.0
    b.inputs["x"] = x.astype(np.float32)
    x = f64(b.inputs["x"])
    e = np.exp(x)
    ref = e / e.sum(axis=axis, keepdims=True)
    out = run(b)["y"]
    assert_close(out, ref)
    np.testing.assert_allclose(np.sum(out, axis=axis), 1.0, rtol=1e-6)


def test_softmax_large_logits_are_stable():
    x = np.array([[1000.0, 999.0, 998.0]], np.float32)
    b = one_layer("softmax", ["r:1", "c:3"], dim="c", values={"x": x})
    e = np.exp(f64(x) - 1000.0)
    assert_close(run(b)["y"], e / e.sum())


# ----------------------------------------------------------------------------------------------------
# structure
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", ["r", "c"])
def test_concat(dim):
    shapes = {"a": {"r": ["r:2", "c:4"], "c": ["r:3", "c:1"]}, "b": {"r": ["r:1", "c:4"], "c": ["r:3", "c:2"]},
              "d": {"r": ["r:3", "c:4"], "c": ["r:3", "c:3"]}}
    b = build([{"name": "y", "op": "concat", "inputs": ["a", "b", "d"], "dim": dim}],
              {n: shapes[n][dim] for n in "abd"}, "y")
    axis = 0 if dim == "r" else 1
    pieces = [b.inputs[n] for n in "abd"]
    total = sum(p.shape[axis] for p in pieces)
    ref = np.zeros((total, 4) if axis == 0 else (3, total))
    off = 0
    for p in pieces:
        n = p.shape[axis]
        if axis == 0:
            ref[off:off + n] = p
        else:
            ref[:, off:off + n] = p
        off += n
    np.testing.assert_array_equal(run(b)["y"], ref)


@pytest.mark.parametrize("dim,start,length", [("c", 0, 2), ("c", 3, 4), ("r", 1, 2), ("c", 6, 1)])
def test_slice(dim, start, length):
    b = one_layer("slice", ["r:3", "c:7"], dim=dim, start=start, len=length)
    x = b.inputs["x"]
    ref = np.array([[x[i, j] for j in range(7) if (dim == "r" or start <= j < start + length)]
                    for i in range(3) if (dim == "c" or start <= i < start + length)])
    np.testing.assert_array_equal(run(b)["y"], ref)


def test_reshape():
    b = one_layer("reshape", ["batch:B", "a:2", "b:6"], dims=["batch:B", "c:3", "d:4"], sizes={"B": 2})
    x = b.inputs["x"]
    flat = [x[n, i, j] for n in range(2) for i in range(2) for j in range(6)]  # row-major order
    ref = np.array(flat).reshape(2, 3, 4)
    out = run(b)["y"]
    np.testing.assert_array_equal(out, ref)


@pytest.mark.parametrize("order", [["c", "a", "b"], ["b", "c", "a"], ["a", "b", "c"], ["c", "b", "a"]])
def test_transpose(order):
    b = one_layer("transpose", ["a:2", "b:3", "c:4"], order=order)
    x = b.inputs["x"]
    pos = {n: i for i, n in enumerate("abc")}
    out = np.asarray(run(b)["y"])
    assert out.shape == tuple(x.shape[pos[n]] for n in order)
    for idx in np.ndindex(*x.shape):
        assert out[tuple(idx[pos[n]] for n in order)] == x[idx]


@pytest.mark.parametrize("xshape", [["c:4"], ["b:3", "one:1"], ["one:1", "c:4"]])
def test_broadcast_to(xshape):
    b = one_layer("broadcast_to", xshape, dims=["a:2", "b:3", "c:4"])
    x = b.inputs["x"]
    out = np.asarray(run(b)["y"])
    assert out.shape == (2, 3, 4)
    for i, j, k in np.ndindex(2, 3, 4):
        src = {1: (k,), 2: (j, 0) if xshape[0].startswith("b") else (0, k)}[len(xshape)]
        assert out[i, j, k] == x[src]


def test_gather_no_prefix():
    # data [n=5, f=3], indices [i=4] -> [i=4, f=3]
    idx = np.array([4, 0, 2, 2], np.int32)
    b = build([{"name": "y", "op": "gather", "input": "x", "indices": "idx", "dim": "n"}],
              {"x": ["n:5", "f:3"], "idx": (["i:4"], "i32")}, "y", values={"idx": idx})
    x = b.inputs["x"]
    ref = np.stack([x[idx[i]] for i in range(4)])
    np.testing.assert_array_equal(run(b)["y"], ref)


def test_gather_batched():
    # data [b=2, n=5, f=3], indices [b=2, i=3, j=2] -> [b, i, j, f] with out[b,i,j,:] = data[b, idx[b,i,j], :]
    rng = np.random.default_rng(3)
    idx = rng.integers(0, 5, size=(2, 3, 2)).astype(np.int32)
    b = build([{"name": "y", "op": "gather", "input": "x", "indices": "idx", "dim": "n"}],
              {"x": ["b:2", "n:5", "f:3"], "idx": (["b:2", "i:3", "j:2"], "i32")}, "y", values={"idx": idx})
    x = b.inputs["x"]
    ref = np.zeros((2, 3, 2, 3), np.float32)
    for bb in range(2):
        for i in range(3):
            for j in range(2):
                ref[bb, i, j] = x[bb, idx[bb, i, j]]
    np.testing.assert_array_equal(run(b)["y"], ref)


def test_gather_one_index_per_row():
    # data [b=3, n=5, f=2], indices [b=3] (I empty) -> [b, f] with out[b] = data[b, idx[b]]
    idx = np.array([4, 0, 2], np.int32)
    b = build([{"name": "y", "op": "gather", "input": "x", "indices": "idx", "dim": "n"}],
              {"x": ["b:3", "n:5", "f:2"], "idx": (["b:3"], "i32")}, "y", values={"idx": idx})
    x = b.inputs["x"]
    np.testing.assert_array_equal(run(b)["y"], np.stack([x[i, idx[i]] for i in range(3)]))


def test_gather_last_dim_two_prefix_dims():
    # data [b=2, t=3, n=6], indices [b=2, t=3, k=2] -> [b, t, k]
    rng = np.random.default_rng(4)
    idx = rng.integers(0, 6, size=(2, 3, 2)).astype(np.int32)
    b = build([{"name": "y", "op": "gather", "input": "x", "indices": "idx", "dim": "n"}],
              {"x": ["b:2", "t:3", "n:6"], "idx": (["b:2", "t:3", "k:2"], "i32")}, "y", values={"idx": idx})
    x = b.inputs["x"]
    ref = np.array([[[x[i, j, idx[i, j, k]] for k in range(2)] for j in range(3)] for i in range(2)])
    np.testing.assert_array_equal(run(b)["y"], ref)


@pytest.mark.parametrize("largest", [True, False])
@pytest.mark.parametrize("dim,axis", [("n", 1), ("b", 0)])
@pytest.mark.parametrize("k", [1, 3])
def test_top_k(largest, dim, axis, k):
    rng = np.random.default_rng(7)
    x = rng.permutation(4 * 6).reshape(4, 6).astype(np.float32)  # distinct values: no ties
    b = one_layer("top_k", ["b:4", "n:6"], values={"x": x}, dim=dim, k=k, largest=largest, out_dim="kk")
    order = np.argsort(-x if largest else x, axis=axis, kind="stable")
    ref = np.take(order, np.arange(k), axis=axis)
    out = run(b)["y"]
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out, ref)


def _fps_reference(x, k, dtype=F64):
    """Farthest point sampling by the definition, one cloud at a time, with distances in `dtype`."""
    x = np.asarray(x, dtype)
    out = np.zeros(x.shape[:-2] + (k,), np.int64)
    for lead in np.ndindex(*x.shape[:-2]):
        pts = x[lead]
        picked = [0]
        nearest = np.full(len(pts), np.inf, dtype)
        for _ in range(k - 1):
            last = pts[picked[-1]]
            nearest = np.minimum(nearest, ((pts - last) ** 2).sum(axis=-1, dtype=dtype))
            picked.append(int(np.argmax(nearest)))  # first maximum: ties go to the lowest index
        out[lead] = picked
    return out


def _fps_model(shape, k, x=None, compute="f32"):
    dims = [f"l{i}:{n}" for i, n in enumerate(shape[:-2])] + [f"pts:{shape[-2]}", f"xyz:{shape[-1]}"]
    if x is None:
        x = np.random.default_rng(11).standard_normal(shape).astype(np.float32)
    layer = {"name": "y", "op": "farthest_point_sample", "input": "x", "dim": "pts", "k": k, "out_dim": "sel"}
    return build([layer], {"x": dims}, "y", values={"x": x}, compute=compute)


@pytest.mark.parametrize("shape,k", [((2, 3, 40, 3), 8), ((1, 64, 3), 64), ((40, 2), 1), ((5, 17, 4), 17)])
def test_farthest_point_sample(shape, k):
    b = _fps_model(shape, k)
    out = run(b)["y"]
    assert out.dtype == np.int32 and out.shape == shape[:-2] + (k,)
    np.testing.assert_array_equal(out, _fps_reference(b.inputs["x"], k))
    if k == shape[-2]:  # sampling every point visits each exactly once
        for lead in np.ndindex(*shape[:-2]):
            np.testing.assert_array_equal(np.sort(out[lead]), np.arange(k))


def test_farthest_point_sample_by_hand():
    # Points on a line at 0, 1, 2, 3, 10: start at 0; 10 (index 4) is farthest from it; then the nearest
    # chosen point is 0 for 1, 2 and 3 (squared distances 1, 4, 9 vs 81, 64, 49 to 10), so 3 wins.
    x = np.array([[0.0], [1.0], [2.0], [3.0], [10.0]], np.float32)
    b = one_layer("farthest_point_sample", ["pts:5", "c:1"], values={"x": x}, dim="pts", k=3, out_dim="sel")
    np.testing.assert_array_equal(run(b)["y"], [0, 4, 3])
    # Equal distances: the lowest index wins (both ends of a symmetric set are 2 away from the middle).
    x = np.array([[0.0, 0.0], [-2.0, 0.0], [2.0, 0.0], [0.0, 1.0]], np.float32)
    b = one_layer("farthest_point_sample", ["pts:4", "c:2"], values={"x": x}, dim="pts", k=3, out_dim="sel")
    np.testing.assert_array_equal(run(b)["y"], [0, 1, 2])


def test_farthest_point_sample_under_jit_and_vmap():
    b = _fps_model((3, 30, 3), 6)
    fn = b.model.fn
    clouds = np.random.default_rng(5).standard_normal((4, 3, 30, 3)).astype(np.float32)
    jitted = jax.jit(fn)(b.params, {"x": clouds[0]})["y"]
    np.testing.assert_array_equal(jitted, _fps_reference(clouds[0], 6))
    # vmap adds a batch axis the graph does not declare; nested under jit as a training loop would use it.
    mapped = jax.jit(jax.vmap(fn, in_axes=(None, 0)))(b.params, {"x": clouds})["y"]
    assert mapped.shape == (4, 3, 6)
    np.testing.assert_array_equal(mapped, _fps_reference(clouds, 6))


def test_farthest_point_sample_gradient_flows_only_through_the_gather():
    # sum(gather(x, fps(x))): the indices are constants to autodiff, so each picked point gets gradient 1.
    layers = [{"name": "s", "op": "farthest_point_sample", "input": "x", "dim": "pts", "k": 4, "out_dim": "sel"},
              {"name": "g", "op": "gather", "input": "x", "indices": "s", "dim": "pts"},
              {"name": "y", "op": "reduce", "input": "g", "kind": "sum", "dims": ["l", "sel", "xyz"]}]
    b = build(layers, {"x": ["l:2", "pts:10", "xyz:3"]}, "y")
    grad = jax.jit(jax.grad(lambda x: b.model.fn(b.params, {"x": x})["y"]))(b.inputs["x"])
    ref = np.zeros((2, 10, 3))
    for lead, picked in enumerate(_fps_reference(b.inputs["x"], 4)):
        ref[lead, picked] = 1.0
    np.testing.assert_array_equal(grad, ref)


def test_farthest_point_sample_bf16_picks_like_f32():
    # Multiples of 1/8 below 8 survive the cast of the inputs to bf16, and their squared distances are exact
    # in f32 but not in bf16: the picks match the float64 reference only if the distances are taken in f32.
    x = (np.random.default_rng(0).integers(-64, 64, size=(4, 64, 3)) / 8).astype(np.float32)
    ref = _fps_reference(x, 24)
    # The case does tell the two apart: bf16 distances pick other points in some of the clouds.
    assert (_fps_reference(x, 24, jnp.bfloat16) != ref).any()
    b = _fps_model((4, 64, 3), 24, x=x, compute="bf16")
    out = run(b)["y"]
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out, ref)


@pytest.mark.parametrize("order", ["cos_sin", "sin_cos"])
@pytest.mark.parametrize("size,max_period,shift", [(16, 10000.0, 0), (8, 100.0, 1), (6, 10000.0, 0)])
def test_sinusoidal(order, size, max_period, shift):
    t = np.array([[0.0, 1.0, 7.5], [50.0, 999.0, 0.25]], np.float32)
    b = one_layer("sinusoidal", ["batch:B", "n:3"], values={"x": t}, dim=f"emb:{size}",
                  max_period=max_period, order=order, shift=shift)
    half = size // 2
    ref = np.zeros((2, 3, size))
    for idx in np.ndindex(2, 3):
        for i in range(half):
            freq = math.exp(-math.log(max_period) * i / (half - shift))
            arg = float(t[idx]) * freq
            first, second = (math.cos(arg), math.sin(arg)) if order == "cos_sin" else (math.sin(arg), math.cos(arg))
            ref[idx + (i,)] = first
            ref[idx + (half + i,)] = second
    out = run(b)["y"]
    # The args reach ~1e3 rad for t=999 and 50: the f32 rounding of t*freq there (half an ulp of 999 is
    # ~3e-5 rad) bounds what any f32 implementation can reach (observed 9e-6), so entries with small t are
    # compared at 1e-6 and the large-t ones at 5e-5.
    assert out.shape == (2, 3, size)
    small = np.abs(t) < 10
    assert_close(np.asarray(out)[small], ref[small])
    assert_close(np.asarray(out)[~small], ref[~small], 5e-5)


def test_sinusoidal_default_is_cos_sin_10000():
    t = np.array([3.0], np.float32)
    b = one_layer("sinusoidal", ["n:1"], values={"x": t}, dim="emb:4")
    freqs = np.array([1.0, math.exp(-math.log(10000.0) / 2)])
    ref = np.concatenate([np.cos(3.0 * freqs), np.sin(3.0 * freqs)])[None]
    assert_close(run(b)["y"], ref)


def test_sinusoidal_of_integer_input():
    t = np.array([0, 3, 10], np.int32)
    b = build([{"name": "y", "op": "sinusoidal", "input": "t", "dim": "emb:4"}], {"t": (["n:3"], "i32")}, "y",
              values={"t": t})
    out = run(b)["y"]
    assert out.dtype == np.float32
    freqs = np.array([1.0, 0.01])
    ref = np.concatenate([np.cos(f64(t)[:, None] * freqs), np.sin(f64(t)[:, None] * freqs)], axis=-1)
    assert_close(out, ref)


def test_stop_gradient_is_identity_forward():
    b = one_layer("stop_gradient", ["a:3", "b:2"])
    np.testing.assert_array_equal(run(b)["y"], b.inputs["x"])


def test_cast_float_to_int_and_back():
    x = np.array([[1.7, -2.2, 3.0]], np.float32)
    b = build([{"name": "i", "op": "cast", "input": "x", "dtype": "i32"},
               {"name": "f", "op": "cast", "input": "i", "dtype": "f32"}],
              {"x": ["r:1", "c:3"]}, {"i": "i", "f": "f"}, values={"x": x})
    out = run(b)
    assert out["i"].dtype == np.int32 and out["f"].dtype == np.float32
    np.testing.assert_array_equal(out["i"], [[1, -2, 3]])  # truncation toward zero, as numpy astype
    np.testing.assert_array_equal(out["f"], [[1.0, -2.0, 3.0]])


def test_mse():
    b = build([{"name": "loss", "op": "mse", "inputs": ["a", "b"]}],
              {"a": ["batch:B", "f:3"], "b": ["batch:B", "f:3"]}, "loss", sizes={"B": 4})
    a, c = f64(b.inputs["a"]), f64(b.inputs["b"])
    ref = sum((a[i, j] - c[i, j]) ** 2 for i in range(4) for j in range(3)) / 12
    out = run(b)["y"]
    assert out.shape == ()
    assert_close(out, ref)


# ----------------------------------------------------------------------------------------------------
# random ops
# ----------------------------------------------------------------------------------------------------


def test_random_normal():
    b = build([{"name": "z", "op": "random_normal", "dims": ["batch:B", "f:4096"]},
               {"name": "y", "op": "add", "inputs": ["x", "z"]}],
              {"x": ["batch:B", "f:4096"]}, {"z": "z", "y": "y"}, sizes={"B": 2})
    k = jax.random.key(0)
    o1 = b.model.apply(b.params, b.inputs, rng=k)
    o2 = b.model.apply(b.params, b.inputs, rng=k)
    o3 = b.model.apply(b.params, b.inputs, rng=jax.random.key(1))
    z = np.asarray(o1["z"])
    assert z.shape == (2, 4096) and z.dtype == np.float32
    np.testing.assert_array_equal(z, o2["z"])
    assert not np.array_equal(z, o3["z"])
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1.0) < 0.05
    np.testing.assert_allclose(o1["y"], b.inputs["x"] + z, rtol=1e-6, atol=1e-6)


def test_random_int():
    b = build([{"name": "y", "op": "random_int", "dims": ["batch:B", "f:1000"], "low": -3, "high": 4},
               {"name": "u", "op": "shift", "input": "x", "by": 0.0}],
              {"x": ["batch:B"]}, {"y": "y", "u": "u"}, sizes={"B": 3})
    out = np.asarray(b.model.apply(b.params, b.inputs, rng=jax.random.key(5))["y"])
    assert out.dtype == np.int32 and out.shape == (3, 1000)
    assert out.min() == -3 and out.max() == 3
    counts = np.bincount(out.ravel() + 3, minlength=7)
    assert np.all(np.abs(counts / out.size - 1 / 7) < 0.03)


@pytest.mark.parametrize("rate", [0.25, 0.5])
def test_dropout(rate):
    b = one_layer("dropout", ["batch:B", "f:4000"], rate=rate)
    x = b.inputs["x"]
    # eval: identity, no rng needed
    np.testing.assert_array_equal(b.model.apply(b.params, b.inputs)["y"], x)
    np.testing.assert_array_equal(b.model.apply(b.params, b.inputs, rng=jax.random.key(0), train=False)["y"], x)
    out = np.asarray(b.model.apply(b.params, b.inputs, rng=jax.random.key(0), train=True)["y"])
    kept = out != 0
    np.testing.assert_allclose(out[kept], f64(x[kept]) / (1 - rate), rtol=1e-6)
    assert abs(kept.mean() - (1 - rate)) < 0.02
    out2 = np.asarray(b.model.apply(b.params, b.inputs, rng=jax.random.key(1), train=True)["y"])
    assert not np.array_equal(out, out2)
