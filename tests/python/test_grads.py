"""Gradients of the lowered graphs (through `m.fn` under jax.grad) against finite differences.

Each test builds a small model, takes a scalar `f(params, inputs) = sum(w * y)` with a fixed random
cotangent `w`, and checks its reverse-mode gradient w.r.t. params and inputs against central differences:
directional derivatives along random directions of all params and inputs at once, plus per-coordinate
differences on a few entries of every array (and `jax.test_util.check_grads` on a few models).
Everything runs in f32, so the step is 1e-3 and tolerances are 1e-2 scale: a wrong gradient (missing
term, wrong scale, transposed weight) is off by O(1).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from conftest import build, one_layer

EPS = 1e-3
TOL = 1e-2


def scalar_fn(b, out="y"):
    m = b.model
    shape = jax.eval_shape(m.fn, b.params, b.inputs)[out].shape
    w = np.random.default_rng(123).standard_normal(shape).astype(np.float32)

    @jax.jit
    def f(params, inputs):
        return jnp.sum(m.fn(params, inputs)[out] * w)

    return f


def check(b, out="y", wrt=("params", "inputs"), eps=EPS, tol=TOL, coords=6, directions=3, with_check_grads=False):
    """Directional and per-coordinate central differences of f(params, inputs) against jax.grad."""
    f = scalar_fn(b, out)
    params = {k: np.asarray(v, np.float32) for k, v in b.params.items()}
    inputs = {k: np.asarray(v, np.float32) for k, v in b.inputs.items()}
    if with_check_grads:
        check_grads(f, (params, inputs), order=1, modes=["rev"], eps=eps, atol=tol, rtol=tol)

    gp, gi = jax.grad(f, argnums=(0, 1))(params, inputs)
    gp = {k: np.asarray(v, np.float64) for k, v in gp.items()}
    gi = {k: np.asarray(v, np.float64) for k, v in gi.items()}
    rng = np.random.default_rng(7)
    trees = {"params": (params, gp), "inputs": (inputs, gi)}

    # directional derivatives: d/dt f(x + t d) at 0 == <grad, d>, d over everything in `wrt`
    for _ in range(directions):
        d = {w: {k: rng.standard_normal(v.shape).astype(np.float32) for k, v in trees[w][0].items()} for w in trees}
        if "params" not in wrt:
            d["params"] = {k: np.zeros_like(v) for k, v in params.items()}
        if "inputs" not in wrt:
            d["inputs"] = {k: np.zeros_like(v) for k, v in inputs.items()}

        def shifted(t):
            return ({k: v + np.float32(t) * d["params"][k] for k, v in params.items()},
                    {k: v + np.float32(t) * d["inputs"][k] for k, v in inputs.items()})

        fd = (float(f(*shifted(eps))) - float(f(*shifted(-eps)))) / (2 * eps)
        ad = sum(float(np.sum(trees[w][1][k] * d[w][k])) for w in ("params", "inputs") for k in trees[w][1])
        assert abs(fd - ad) <= tol * max(1.0, abs(ad)), f"directional derivative: grad {ad} vs fd {fd}"

    scale = max([1.0] + [float(np.max(np.abs(g))) for t in wrt for g in trees[t][1].values() if g.size])
    for which in wrt:
        tree, grads = trees[which]
        for name in sorted(tree):
            base = np.asarray(tree[name], np.float32)
            for _ in range(coords):
                idx = tuple(int(rng.integers(0, n)) for n in base.shape)
                plus, minus = base.copy(), base.copy()
                plus[idx] += eps
                minus[idx] -= eps

                def at(v):
                    t = dict(tree, **{name: v})
                    return float(f(t, inputs) if which == "params" else f(params, t))

                fd = (at(plus) - at(minus)) / (2 * eps)
                g = float(np.asarray(grads[name])[idx])
                assert abs(fd - g) <= tol * scale, f"d f / d {which}[{name}]{idx}: grad {g} vs fd {fd}"
    return gp, gi


def test_linear():
    b = build([{"name": "fc", "op": "linear", "input": "x", "out": "h:4"}], {"x": ["batch:B", "feat:3"]}, "fc")
    gp, gi = check(b, with_check_grads=True)
    # Exact values for a linear layer: dW = x^T w, db = sum_batch w, dx = w W^T.
    w = np.random.default_rng(123).standard_normal((2, 4)).astype(np.float32)
    x, W = b.inputs["x"], b.params["fc.weight"]
    np.testing.assert_allclose(gp["fc.weight"], x.T @ w, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gp["fc.bias"], w.sum(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gi["x"], w @ W.T, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("activation", ["gelu", "mish", "silu"])
def test_mlp(activation):
    b = build([{"name": "net", "op": "mlp", "input": "x", "widths": ["h:5", "h:5", "o:2"],
                "activation": activation}], {"x": ["batch:B", "feat:3"]}, "net", sizes={"B": 3})
    check(b)


@pytest.mark.parametrize("affine", [True, False])
def test_layer_norm(affine):
    b = build([{"name": "ln", "op": "layer_norm", "input": "x", "dim": "feat", "affine": affine}],
              {"x": ["batch:B", "feat:6"]}, "ln")
    check(b, with_check_grads=True)


def test_layer_norm_inner_dim():
    b = build([{"name": "ln", "op": "layer_norm", "input": "x", "dim": "tok"}], {"x": ["batch:B", "tok:4", "feat:3"]},
              "ln")
    check(b)


@pytest.mark.parametrize("groups", [1, 2])
def test_group_norm(groups):
    b = build([{"name": "gn", "op": "group_norm", "input": "x", "groups": groups}],
              {"x": ["batch:B", "ch:4", "len:5"]}, "gn")
    check(b)


@pytest.mark.parametrize("stride,padding", [(2, 1)])
def test_conv1d(stride, padding):
    b = build([{"name": "conv", "op": "conv1d", "input": "x", "out": "c:3", "kernel": 3, "stride": stride,
                "padding": padding, "out_length": "l2"}], {"x": ["batch:B", "ch:2", "len:8"]}, "conv")
    check(b)


@pytest.mark.parametrize("stride,padding,output_padding", [(2, 1, 1)])
def test_conv_transpose1d(stride, padding, output_padding):
    b = build([{"name": "up", "op": "conv_transpose1d", "input": "x", "out": "c:3", "kernel": 3, "stride": stride,
                "padding": padding, "output_padding": output_padding, "out_length": "l2"}],
              {"x": ["batch:B", "ch:2", "len:5"]}, "up")
    check(b)


@pytest.mark.parametrize("heads", [2])
def test_self_attention(heads):
    b = build([{"name": "attn", "op": "self_attention", "input": "x", "heads": heads}],
              {"x": ["batch:B", "seq:3", "feat:4"]}, "attn")
    check(b, with_check_grads=True)


def test_causal_attention():
    b = build([{"name": "a", "op": "attention", "q": "q", "k": "k", "v": "v", "heads": 2, "causal": True}],
              {"q": ["batch:B", "t:4", "e:4"], "k": ["batch:B", "t:4", "e:4"], "v": ["batch:B", "t:4", "e:2"]}, "a")
    check(b)


def test_cross_attention():
    b = build([{"name": "xa", "op": "cross_attention", "input": "x", "context": "c", "heads": 2}],
              {"x": ["batch:B", "tq:2", "feat:4"], "c": ["batch:B", "tk:3", "feat:4"]}, "xa")
    check(b)


@pytest.mark.parametrize("dim", ["c", "r"])
def test_softmax(dim):
    b = one_layer("softmax", ["r:3", "c:4"], dim=dim)
    check(b)


@pytest.mark.parametrize("kind", ["max", "mean", "var"])
def test_reduce(kind):
    b = build([{"name": "h", "op": "linear", "input": "x", "out": "h:5"},
               {"name": "y", "op": "reduce", "input": "h", "kind": kind, "dims": ["h"]}],
              {"x": ["batch:B", "feat:3"]}, "y", sizes={"B": 4})
    check(b)


def test_reduce_max_gradient_goes_to_the_argmax():
    x = np.array([[0.1, 3.0, -1.0], [2.0, 0.5, 1.0]], np.float32)
    b = one_layer("reduce", ["r:2", "c:3"], values={"x": x}, kind="max", dims=["c"])
    g = jax.grad(lambda inp: jnp.sum(b.model.fn(b.params, inp)["y"] * jnp.array([1.0, 2.0])))({"x": x})
    np.testing.assert_array_equal(g["x"], [[0.0, 1.0, 0.0], [2.0, 0.0, 0.0]])


def test_sinusoidal():
    t = np.array([[0.3, 1.7], [2.5, 0.9]], np.float32)
    b = one_layer("sinusoidal", ["batch:B", "n:2"], values={"x": t}, dim="emb:8")
    check(b)


def test_mse_and_loss_fn():
    b = build([{"name": "net", "op": "mlp", "input": "x", "widths": ["h:4", "o:2"], "activation": "gelu"},
               {"name": "loss", "op": "mse", "inputs": ["net", "t"]}],
              {"x": ["batch:B", "feat:3"], "t": ["batch:B", "o:2"]}, {"loss": "loss", "pred": "net"})
    check(b, out="loss")
    lf = b.model.loss_fn("loss")
    (loss, aux), g = jax.jit(jax.value_and_grad(lf, has_aux=True))(b.params, b.inputs)
    assert aux == {}  # pred is not a scalar: not a metric
    g_ref = jax.jit(jax.grad(lambda p: b.model.fn(p, b.inputs)["loss"]))(b.params)
    for k in g_ref:
        np.testing.assert_allclose(g[k], g_ref[k], rtol=1e-6, atol=1e-7)


def test_stop_gradient_blocks_everything():
    b = build([{"name": "fc", "op": "linear", "input": "x", "out": "h:4"},
               {"name": "y", "op": "stop_gradient", "input": "fc"}], {"x": ["batch:B", "feat:3"]}, "y")
    f = scalar_fn(b)
    gp, gi = jax.grad(f, argnums=(0, 1))(b.params, b.inputs)
    assert set(gp) == {"fc.weight", "fc.bias"}
    for g in list(gp.values()) + list(gi.values()):
        np.testing.assert_array_equal(g, np.zeros_like(g))


def test_stop_gradient_blocks_only_its_branch():
    # y = sg(h) + h: the gradient is that of h alone (half of d(2h)).
    b = build([{"name": "fc", "op": "linear", "input": "x", "out": "h:4"},
               {"name": "s", "op": "stop_gradient", "input": "fc"},
               {"name": "y", "op": "add", "inputs": ["s", "fc"]},
               {"name": "y2", "op": "add", "inputs": ["fc", "fc"]}],
              {"x": ["batch:B", "feat:3"]}, {"y": "y", "y2": "y2"})
    f1, f2 = scalar_fn(b, "y"), scalar_fn(b, "y2")
    g1 = jax.grad(f1, argnums=(0, 1))(b.params, b.inputs)
    g2 = jax.grad(f2, argnums=(0, 1))(b.params, b.inputs)
    for t1, t2 in zip(g1, g2):
        for k in t1:
            np.testing.assert_allclose(np.asarray(t1[k]) * 2, t2[k], rtol=1e-6, atol=1e-7)
            assert np.any(np.asarray(t1[k]) != 0)
