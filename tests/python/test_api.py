"""The Python API around the lowering: tracing discipline, vmap, training, optimiser and EMA helpers,
emitted artifacts, the bf16 compute mode, and the errors raised for bad specs and bad calls."""
import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import afro
from conftest import assert_close, build, make_spec, random_params, rel_err

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))

MLP_LAYERS = [
    {"name": "net", "op": "mlp", "input": "x", "widths": ["h:16", "h:16", "o:2"], "activation": "gelu"},
    {"name": "loss", "op": "mse", "inputs": ["net", "t"]},
]
MLP_INPUTS = {"x": ["batch:B", "feat:3"], "t": ["batch:B", "o:2"]}


def mlp(**kw):
    return build(MLP_LAYERS, MLP_INPUTS, {"pred": "net", "loss": "loss"}, **kw)


def batch(n, seed=0):
    rng = np.random.default_rng(seed)
    return {"x": rng.standard_normal((n, 3)).astype(np.float32), "t": rng.standard_normal((n, 2)).astype(np.float32)}


# ----------------------------------------------------------------------------------------------------
# tracing
# ----------------------------------------------------------------------------------------------------


def test_apply_traces_once_per_input_shape():
    b = mlp()
    m, p = b.model, b.params
    assert m.trace_count == 0
    for _ in range(3):
        m.apply(p, batch(4))
    assert m.trace_count == 1
    m.apply(random_params(m, seed=5), batch(4, seed=1))  # new values, same shapes: cached
    assert m.trace_count == 1
    m.apply(p, batch(7))  # new batch size: one more trace
    assert m.trace_count == 2
    m.apply(p, batch(7))
    m.apply(p, batch(4))
    assert m.trace_count == 2
    m.apply(p, batch(4), train=True)  # train is static: a new trace, once
    m.apply(p, batch(4), train=True)
    assert m.trace_count == 3


def test_user_jit_of_fn_traces_once_per_shape():
    b = mlp()
    m = b.model
    f = jax.jit(m.fn)
    out1 = f(b.params, batch(3))
    for s in range(3):
        f(b.params, batch(3, seed=s))
    assert m.trace_count == 1
    f(b.params, batch(5))
    assert m.trace_count == 2
    # the raw fn and the jitted apply agree (jax may share the trace of the same callable between the two
    # jit wrappers, so apply adds at most one trace), and a jitted grad traces once too
    np.testing.assert_array_equal(out1["pred"], m.apply(b.params, batch(3))["pred"])
    n = m.trace_count
    assert n in (2, 3)
    g = jax.jit(jax.grad(lambda p, x: m.fn(p, x)["loss"]))
    g(b.params, batch(3))
    g(b.params, batch(3, seed=1))
    assert m.trace_count == n + 1


def test_trace_count_is_per_model():
    spec = make_spec(MLP_LAYERS, MLP_INPUTS, {"pred": "net", "loss": "loss"})
    m1, m2 = afro.Model(spec), afro.Model(spec)
    p = random_params(m1)
    m1.apply(p, batch(2))
    assert (m1.trace_count, m2.trace_count) == (1, 0)
    m2.apply(p, batch(2))
    assert (m1.trace_count, m2.trace_count) == (1, 1)


def test_train_step_compiles_once():
    b = mlp()
    step, tx = b.model.train_step("loss", "lr = 1e-3")
    params = jax.tree.map(jnp.asarray, b.params)
    state = tx.init(params)
    for i in range(4):
        params, state, _ = step(params, state, batch(4, seed=i), jax.random.key(i))
    assert step._cache_size() == 1


# ----------------------------------------------------------------------------------------------------
# vmap, outputs, loss_fn
# ----------------------------------------------------------------------------------------------------


def test_vmap_over_inputs_equals_loop():
    b = mlp()
    m = b.model
    xs = {k: np.stack([batch(3, seed=s)[k] for s in range(5)]) for k in ("x", "t")}  # [5, 3, ...]
    out = jax.vmap(m.fn, in_axes=(None, 0))(b.params, xs)
    assert out["pred"].shape == (5, 3, 2) and out["loss"].shape == (5,)
    for s in range(5):
        ref = m.apply(b.params, {k: v[s] for k, v in xs.items()})
        assert_close(out["pred"][s], ref["pred"])
        assert_close(out["loss"][s], ref["loss"])


def test_vmap_over_params_equals_loop():
    b = mlp()
    m = b.model
    ensemble = [random_params(m, seed=s) for s in range(3)]
    stacked = jax.tree.map(lambda *a: np.stack(a), *ensemble)
    x = batch(4)
    out = jax.jit(jax.vmap(m.fn, in_axes=(0, None)))(stacked, x)
    for s, p in enumerate(ensemble):
        assert_close(out["pred"][s], m.apply(p, x)["pred"])


def test_outputs_restrict_the_plan():
    spec = make_spec(MLP_LAYERS, MLP_INPUTS, {"pred": "net", "loss": "loss"})
    full = afro.Model(spec)
    pred_only = afro.Model(spec, outputs=["pred"])
    assert sorted(full.input_names) == ["t", "x"]
    assert pred_only.input_names == ["x"]
    p = random_params(full)
    x = batch(3)
    out = pred_only.apply(p, {"x": x["x"]})  # the target is not needed
    assert list(out) == ["pred"]
    np.testing.assert_array_equal(out["pred"], full.apply(p, x)["pred"])


def test_loss_fn_returns_scalar_metrics_as_aux():
    layers = MLP_LAYERS + [{"name": "mae", "op": "reduce", "input": "absdiff", "kind": "mean", "dims": ["batch", "o"]}]
    layers.insert(1, {"name": "diff", "op": "sub", "inputs": ["net", "t"]})
    layers.insert(2, {"name": "absdiff", "op": "abs", "input": "diff"})
    b = build(layers, MLP_INPUTS, {"pred": "net", "loss": "loss", "mae": "mae"})
    loss, aux = jax.jit(b.model.loss_fn("loss"))(b.params, b.inputs)
    full = b.model.apply(b.params, b.inputs)
    assert set(aux) == {"mae"}
    assert_close(loss, full["loss"])
    assert_close(aux["mae"], np.mean(np.abs(np.asarray(full["pred"], np.float64) - b.inputs["t"])))


# ----------------------------------------------------------------------------------------------------
# training, optimiser, EMA
# ----------------------------------------------------------------------------------------------------


def test_train_step_lowers_the_loss():
    b = mlp(sizes={"B": 16})
    m = b.model
    params = b.params
    step, tx = m.train_step("loss", "lr = 1e-2\nweight_decay = 0.0")
    state = tx.init(params)
    data = batch(16, seed=3)
    losses = []
    for i in range(100):
        params, state, metrics = step(params, state, data, jax.random.key(i))
        losses.append(float(metrics["loss"]))
    assert set(metrics) == {"loss", "grad_norm"}
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.5 * losses[0], (losses[0], losses[-1])
    # the reported loss is that of the parameters before the step
    assert_close(float(m.apply(params, data)["loss"]), float(jax.jit(m.loss_fn("loss"))(params, data)[0]))


def test_train_step_metrics_match_value_and_grad():
    b = mlp()
    m = b.model
    step, tx = m.train_step("loss", "lr = 1e-3")
    (loss, _), grads = jax.jit(jax.value_and_grad(m.loss_fn("loss"), has_aux=True))(b.params, b.inputs)
    gnorm = math.sqrt(sum(float(np.sum(np.asarray(g, np.float64) ** 2)) for g in grads.values()))
    params = {k: np.array(v) for k, v in b.params.items()}
    _, _, metrics = step(params, tx.init(params), b.inputs, jax.random.key(0))
    assert_close(metrics["loss"], loss)
    assert_close(metrics["grad_norm"], gnorm)


def test_train_step_applies_adamw():
    # One step through the model's train_step equals the AdamW formula on jax.grad of the loss.
    b = mlp()
    m = b.model
    lr, wd = 1e-2, 0.1
    step, tx = m.train_step("loss", f"lr = {lr}\nweight_decay = {wd}")
    grads = jax.jit(jax.grad(lambda p: m.loss_fn("loss")(p, b.inputs)[0]))(b.params)
    params = {k: np.array(v) for k, v in b.params.items()}
    new, _, _ = step(dict(params), tx.init(params), b.inputs, jax.random.key(0))
    for k in params:
        g = np.asarray(grads[k], np.float64)
        expected = params[k] - lr * (g / (np.abs(g) + 1e-8) + wd * params[k])
        np.testing.assert_allclose(new[k], expected, rtol=1e-5, atol=1e-6)


def test_train_step_parameter_groups_use_their_own_rate():
    # The first layer (prefix "net.0.") trains at 1e-4, the rest at 1e-2: one AdamW step moves each entry by
    # lr * g / (|g| + eps) of its group.
    b = mlp()
    m = b.model
    step, opt = m.train_step("loss", 'lr = 1e-2\nweight_decay = 0.0\ngroups = [{ prefix = "net.0.", lr = 1e-4 }]')
    grads = jax.jit(jax.grad(lambda p: m.loss_fn("loss")(p, b.inputs)[0]))(b.params)
    params = {k: np.array(v) for k, v in b.params.items()}
    new, _, _ = step(dict(params), opt.init(params), b.inputs, jax.random.key(0))
    for k in params:
        lr = 1e-4 if k.startswith("net.0.") else 1e-2
        g = np.asarray(grads[k], np.float64)
        np.testing.assert_allclose(new[k], params[k] - lr * g / (np.abs(g) + 1e-8), rtol=1e-5, atol=1e-7)


@functools.lru_cache(maxsize=None)
def _mlp_file():
    """configs/models/mlp.toml, lowered and initialised once (init compiles a threefry draw per parameter)."""
    m = afro.Model(os.path.join(REPO, "configs", "models", "mlp.toml"))
    return m, m.init(0)


def test_train_step_uses_the_model_files_optimizer():
    m, params = _mlp_file()
    params = {k: np.array(v) for k, v in params.items()}
    before = {k: np.array(v) for k, v in params.items()}
    step, tx = m.train_step()  # loss="loss", the file's [optimizer]: warm-up from lr 0
    rng = np.random.default_rng(0)
    data = {"x": rng.standard_normal((4, 3)).astype(np.float32), "target": rng.standard_normal((4, 10)).astype(np.float32)}
    state = tx.init(params)
    params, state, _ = step(params, state, data, jax.random.key(0))
    for k in before:  # first warm-up step has learning rate 0: nothing moves
        np.testing.assert_array_equal(params[k], before[k])
    params, state, _ = step(params, state, data, jax.random.key(1))
    assert any(not np.array_equal(params[k], before[k]) for k in before)


def test_train_step_runs_in_training_mode():
    # The step calls the loss with train=True: dropout is active and driven by the step's rng.
    b = build([{"name": "fc", "op": "linear", "input": "x", "out": "o:2"},
               {"name": "drop", "op": "dropout", "input": "fc", "rate": 0.5},
               {"name": "loss", "op": "mse", "inputs": ["drop", "t"]}],
              {"x": ["batch:B", "feat:3"], "t": ["batch:B", "o:2"]}, {"loss": "loss"}, sizes={"B": 64},
              values=batch(64))
    step, tx = b.model.train_step("loss", "lr = 1e-3")
    eval_loss = float(b.model.apply(b.params, b.inputs)["loss"])
    losses = []
    for seed in (0, 0, 1):
        params = {k: np.array(v) for k, v in b.params.items()}
        _, _, metrics = step(params, tx.init(params), b.inputs, jax.random.key(seed))
        losses.append(float(metrics["loss"]))
    assert losses[0] == losses[1] != losses[2]
    assert eval_loss not in losses


def test_train_step_needs_an_optimizer():
    b = mlp()
    with pytest.raises(ValueError, match="no optimizer"):
        b.model.train_step("loss")


def _adamw_reference(params, grads_seq, lrs, b1=0.95, b2=0.999, eps=1e-8, wd=1e-6, clip=None):
    """AdamW written out (optax order: Adam direction + decoupled weight decay, times the lr)."""
    p = {k: np.asarray(v, np.float64) for k, v in params.items()}
    mom = {k: np.zeros_like(v) for k, v in p.items()}
    vel = {k: np.zeros_like(v) for k, v in p.items()}
    for t, (g, lr) in enumerate(zip(grads_seq, lrs), start=1):
        g = {k: np.asarray(v, np.float64) for k, v in g.items()}
        if clip is not None:
            norm = math.sqrt(sum(float(np.sum(v**2)) for v in g.values()))
            if norm > clip:
                g = {k: v * clip / norm for k, v in g.items()}
        for k in p:
            mom[k] = b1 * mom[k] + (1 - b1) * g[k]
            vel[k] = b2 * vel[k] + (1 - b2) * g[k] ** 2
            mhat = mom[k] / (1 - b1**t)
            vhat = vel[k] / (1 - b2**t)
            p[k] = p[k] - lr * (mhat / (np.sqrt(vhat) + eps) + wd * p[k])
    return p


def _run_tx(tx, params, grads_seq):
    @jax.jit
    def step(p, state, g):
        upd, state = tx.update(g, state, p)
        return optax.apply_updates(p, upd), state

    p = {k: jnp.asarray(v) for k, v in params.items()}
    state = tx.init(p)
    for g in grads_seq:
        p, state = step(p, state, g)
    return p


def _grads(n, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    return [{"w": (scale * rng.standard_normal((3, 4))).astype(np.float32),
             "b": (scale * rng.standard_normal(4)).astype(np.float32)} for _ in range(n)]


PARAMS0 = {"w": np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4), "b": np.array([0.5, -0.5, 2.0, 0.1], np.float32)}


def test_optimizer_first_adamw_step():
    lr, wd = 1e-2, 0.05
    tx = afro.optimizer(f"lr = {lr}\nweight_decay = {wd}")
    g = _grads(1)[0]
    new = _run_tx(tx, PARAMS0, [g])
    for k in g:
        expected = PARAMS0[k] - lr * (g[k] / (np.abs(g[k]) + 1e-8) + wd * PARAMS0[k])
        np.testing.assert_allclose(new[k], expected, rtol=1e-6, atol=1e-7)


def test_optimizer_defaults_are_the_documented_adamw():
    # b1 = 0.95, b2 = 0.999, eps = 1e-8, weight_decay = 1e-6, constant schedule.
    gs = _grads(5, seed=1)
    new = _run_tx(afro.optimizer("lr = 0.05"), PARAMS0, gs)
    ref = _adamw_reference(PARAMS0, gs, [0.05] * 5)
    for k in ref:
        assert_close(new[k], ref[k], 1e-5)
    # and the betas are not optax's defaults (0.9): a different b1 gives a measurably different result
    other = _adamw_reference(PARAMS0, gs, [0.05] * 5, b1=0.9)
    assert rel_err(new["w"], other["w"]) > 1e-4


def test_optimizer_explicit_hyperparameters():
    gs = _grads(4, seed=2)
    tx = afro.optimizer("lr = 0.02\nb1 = 0.8\nb2 = 0.9\neps = 1e-3\nweight_decay = 0.3")
    ref = _adamw_reference(PARAMS0, gs, [0.02] * 4, b1=0.8, b2=0.9, eps=1e-3, wd=0.3)
    new = _run_tx(tx, PARAMS0, gs)
    for k in ref:
        assert_close(new[k], ref[k], 1e-5)


def _warmup_cosine(t, peak, warmup, decay, end):
    if t < warmup:
        return peak * t / warmup
    frac = min(t - warmup, decay - warmup) / (decay - warmup)
    return end + (peak - end) * 0.5 * (1 + math.cos(math.pi * frac))


def test_optimizer_warmup_cosine_schedule():
    peak, warmup, decay, end = 0.1, 3, 8, 0.01
    tx = afro.optimizer(f"lr = {peak}\nweight_decay = 0.0\n"
                        f"schedule = {{kind = \"warmup_cosine\", warmup_steps = {warmup}, decay_steps = {decay}, "
                        f"end_value = {end}}}")
    gs = _grads(11, seed=3)
    lrs = [_warmup_cosine(t, peak, warmup, decay, end) for t in range(11)]  # step t uses lr(t), t from 0
    assert lrs[0] == 0.0 and lrs[warmup] == pytest.approx(peak) and lrs[10] == pytest.approx(end)
    ref = _adamw_reference(PARAMS0, gs, lrs, wd=0.0)
    new = _run_tx(tx, PARAMS0, gs)
    for k in ref:
        assert_close(new[k], ref[k], 1e-5)
    # matches optax's own schedule too
    sched = optax.warmup_cosine_decay_schedule(0.0, peak, warmup, decay, end)
    np.testing.assert_allclose([float(sched(t)) for t in range(11)], lrs, rtol=1e-6, atol=1e-9)


def test_optimizer_clip_grad_norm():
    # Step 1: gradient of norm ~50 clipped to 1; step 2: small gradient, unclipped.
    g1, g2 = _grads(1, seed=4, scale=15.0)[0], _grads(1, seed=5, scale=0.05)[0]
    tx = afro.optimizer("lr = 0.1\nclip_grad_norm = 1.0")
    new = _run_tx(tx, PARAMS0, [g1, g2])
    ref = _adamw_reference(PARAMS0, [g1, g2], [0.1, 0.1], clip=1.0)
    unclipped = _adamw_reference(PARAMS0, [g1, g2], [0.1, 0.1])
    for k in ref:
        assert_close(new[k], ref[k], 1e-5)
    assert rel_err(unclipped["w"], ref["w"]) > 1e-3  # the clipping is visible


@pytest.mark.parametrize("bad,msg", [
    ("lr = -1.0", "lr must be positive"),
    ("lr = 0.1\nb1 = 1.5", "b1 must be in [0, 1)"),
    ("lr = 0.1\nschedule = {kind = \"warmup_cosine\", warmup_steps = 5, decay_steps = 5, end_value = 0.0}",
     "decay_steps (5) must exceed warmup_steps (5)"),
    ("lr = 0.1\nclip_grad_norm = 0.0", "clip_grad_norm must be positive"),
    ("lr = 0.1\nmomentum = 0.9", "unknown field `momentum`"),
    ("lr = 0.1\nname = \"sgd\"", "unknown optimizer `sgd`"),
    ("weight_decay = 0.1", "lr"),
])
def test_optimizer_rejects_bad_tables(bad, msg):
    with pytest.raises(ValueError) as e:
        afro.optimizer(bad)
    assert msg in str(e.value)


def test_ema_update():
    ema = afro.ema_update()
    rng = np.random.default_rng(0)
    target = {"a": rng.standard_normal((3, 4)).astype(np.float32), "b": {"c": rng.standard_normal(5).astype(np.float32)}}
    online = jax.tree.map(lambda x: (x + rng.standard_normal(x.shape)).astype(np.float32), target)
    for mom in (0.9, 0.0, 1.0, 0.999):
        expected = jax.tree.map(lambda t, o: mom * np.float64(t) + (1 - mom) * np.float64(o), target, online)
        out = ema(jax.tree.map(jnp.array, target), online, mom)  # target is donated: pass a copy
        assert jax.tree.structure(out) == jax.tree.structure(target)
        for got, ref in zip(jax.tree.leaves(out), jax.tree.leaves(expected)):
            assert_close(got, ref)


# ----------------------------------------------------------------------------------------------------
# emitted artifacts
# ----------------------------------------------------------------------------------------------------


def test_emit_stablehlo_and_jaxpr():
    b = mlp(dims={"B": 4})
    text = b.model.emit("stablehlo", dims={"B": 6})
    assert "stablehlo.dot_general" in text
    assert "tensor<6x3xf32>" in text  # the dims override reaches the input shapes
    default = b.model.emit("stablehlo")  # [dims] B = 4
    assert "tensor<4x3xf32>" in default and "tensor<6x3xf32>" not in default
    jaxpr = b.model.emit("jaxpr", dims={"B": 5})
    assert "dot_general" in jaxpr and "f32[5,3]" in jaxpr


def test_emit_export_round_trip():
    b = mlp()
    blob = b.model.emit("export", dims={"B": 3})
    assert isinstance(blob, bytes)
    exp = jax.export.deserialize(bytearray(blob))
    x = batch(3, seed=9)
    got = exp.call(b.params, x, None)
    ref = b.model.apply(b.params, x)
    assert set(got) == set(ref) == {"pred", "loss"}
    for k in ref:
        assert_close(got[k], ref[k])


def test_emit_export_with_rng():
    b = build([{"name": "z", "op": "random_normal", "dims": ["batch:B", "f:4"]},
               {"name": "y", "op": "add", "inputs": ["x", "z"]}], {"x": ["batch:B", "f:4"]}, "y", dims={"B": 2})
    exp = jax.export.deserialize(bytearray(b.model.emit("export")))
    key = jax.random.key(3)
    np.testing.assert_array_equal(exp.call(b.params, b.inputs, key)["y"], b.model.apply(b.params, b.inputs, rng=key)["y"])


def test_emit_errors():
    b = mlp()  # no [dims]
    with pytest.raises(Exception, match="symbol B"):
        b.model.emit("stablehlo")
    with pytest.raises(ValueError, match="unknown emit kind `mlir`"):
        b.model.emit("mlir", dims={"B": 2})


# ----------------------------------------------------------------------------------------------------
# bf16 compute
# ----------------------------------------------------------------------------------------------------


BF16_MODELS = {
    "transformer": ([
        {"name": "emb", "op": "linear", "input": "x", "out": "feat:16"},
        {"name": "ln", "op": "layer_norm", "input": "emb", "dim": "feat"},
        {"name": "attn", "op": "self_attention", "input": "ln", "heads": 2},
        {"name": "res", "op": "add", "inputs": ["emb", "attn"]},
        {"name": "head", "op": "mlp", "input": "res", "widths": ["h:32", "o:4"], "activation": "gelu"},
    ], {"x": ["batch:B", "tok:5", "c:3"]}, {"y": "head"}),
    "conv": ([
        {"name": "conv", "op": "conv1d", "input": "x", "out": "c:8", "kernel": 3, "padding": 1, "out_length": "len"},
        {"name": "gn", "op": "group_norm", "input": "conv", "groups": 2},
        {"name": "act", "op": "mish", "input": "gn"},
        {"name": "up", "op": "conv_transpose1d", "input": "act", "out": "c2:4", "kernel": 4, "stride": 2,
         "padding": 1, "out_length": "len2"},
        {"name": "sm", "op": "softmax", "input": "up", "dim": "len2"},
        {"name": "v", "op": "reduce", "input": "up", "kind": "var", "dims": ["len2"]},
    ], {"x": ["batch:B", "ch:3", "len:8"]}, {"y": "up", "sm": "sm", "v": "v"}),
}


@pytest.mark.parametrize("name", sorted(BF16_MODELS))
def test_bf16_compute_is_close_to_f32(name):
    layers, inputs, outputs = BF16_MODELS[name]
    f32 = build(layers, inputs, outputs, sizes={"B": 3}, param_scale=0.3)
    bf16 = build(layers, inputs, outputs, sizes={"B": 3}, param_scale=0.3, compute="bf16")
    a = f32.model.apply(f32.params, f32.inputs)
    c = bf16.model.apply(f32.params, f32.inputs)
    assert set(a) == set(c)
    for k in a:
        assert c[k].dtype == np.float32
        err = rel_err(c[k], a[k])
        assert 0 < err < 2e-2, (k, err)  # > 0: the bf16 path really computes in bf16


def test_bf16_compute_integer_outputs_stay_integer():
    b = build([{"name": "y", "op": "top_k", "input": "x", "dim": "n", "k": 2, "out_dim": "kk"}], {"x": ["n:5"]}, "y",
              compute="bf16", values={"x": np.array([1.0, 5.0, 3.0, 4.0, 2.0], np.float32)})
    out = b.model.apply(b.params, b.inputs)["y"]
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out, [1, 3])


def test_bad_compute_dtype():
    with pytest.raises(ValueError, match="compute dtype"):
        afro.Model(make_spec([{"name": "y", "op": "neg", "input": "x"}], {"x": ["a:2"]}, "y"), compute="i32")


# ----------------------------------------------------------------------------------------------------
# spec errors
# ----------------------------------------------------------------------------------------------------

X = {"x": ["batch:B", "feat:3"]}

BAD_SPECS = [
    # (id, layers, inputs, output, substrings)
    ("matmul_shapes",
     [{"name": "w", "op": "param", "shape": ["feat:4", "out:2"], "init": {"kind": "zeros"}},
      {"name": "enc.fc2", "op": "matmul", "inputs": ["x", "w"]}], X, "enc.fc2",
     ["(mat_mul)", "contracted dimensions differ", "[batch=B, feat=3] f32", "[feat=4, out=2] f32"]),
    ("group_norm_groups",
     [{"name": "enc.gn", "op": "group_norm", "input": "x", "groups": 4}], {"x": ["batch:B", "ch:6", "len:5"]},
     "enc.gn", ["`enc.gn` (group_norm)", "4 groups do not divide 6 channels", "[batch=B, ch=6, len=5] f32"]),
    ("layer_norm_dim",
     [{"name": "enc.ln", "op": "layer_norm", "input": "x", "dim": "hidden"}], X, "enc.ln",
     ["`enc.ln` (layer_norm)", "no dimension named `hidden`", "[batch=B, feat=3] f32"]),
    ("conv_too_short",
     [{"name": "conv", "op": "conv1d", "input": "x", "out": "c:2", "kernel": 9, "out_length": "l2"}],
     {"x": ["batch:B", "ch:3", "len:5"]}, "conv", ["`conv` (conv1d)", "shorter than the kernel span 9"]),
    ("heads",
     [{"name": "blk.attn", "op": "self_attention", "input": "x", "heads": 3}], {"x": ["batch:B", "t:2", "feat:4"]},
     "blk.attn", ["blk.attn", "3 heads do not divide 4 features"]),
    ("broadcast_names",
     [{"name": "y", "op": "add", "inputs": ["x", "z"]}], {"x": ["batch:B", "feat:3"], "z": ["other:3"]}, "y",
     ["(add)", "cannot broadcast dimension feat=3 against other=3"]),
    ("unknown_value",
     [{"name": "y", "op": "linear", "input": "nope", "out": "h:2"}], X, "y", ["layer `y`", "unknown value `nope`"]),
    ("unknown_op", [{"name": "y", "op": "lineer", "input": "x"}], X, "y", ["layer `y`", "lineer"]),
    ("unknown_field",
     [{"name": "y", "op": "linear", "input": "x", "out": "h:4", "sise": 3}], X, "y", ["layer `y`", "unknown field `sise`"]),
    ("duplicate_name",
     [{"name": "y", "op": "neg", "input": "x"}, {"name": "y", "op": "exp", "input": "x"}], X, "y",
     ["layer name `y` is already used"]),
    ("top_k_too_big",
     [{"name": "y", "op": "top_k", "input": "x", "dim": "feat", "k": 4, "out_dim": "kk"}], X, "y",
     ["(top_k)", "k = 4 must be in 1..=3"]),
    ("farthest_point_sample_too_big",
     [{"name": "y", "op": "farthest_point_sample", "input": "x", "dim": "pts", "k": 6, "out_dim": "kk"}],
     {"x": ["batch:B", "pts:5", "xyz:3"]}, "y",
     ["`y` (farthest_point_sample)", "k = 6 must be in 1..=5 (size of `pts`)"]),
    ("unknown_output", [{"name": "y", "op": "neg", "input": "x"}], X, "yy", ["output `y`", "unknown value `yy`"]),
    ("reshape_numel",
     [{"name": "y", "op": "reshape", "input": "x", "dims": ["batch:B", "f:4"]}], X, "y",
     ["(reshape)", "element counts differ"]),
    ("mlp_no_widths", [{"name": "net", "op": "mlp", "input": "x", "widths": []}], X, "net",
     ["(mlp)", "at least one layer width"]),
    ("gather_float_indices",
     [{"name": "y", "op": "gather", "input": "x", "indices": "i", "dim": "feat"}],
     {"x": ["batch:B", "feat:3"], "i": ["batch:B", "j:2"]}, "y", ["(gather)", "indices must be i32"]),
    ("dropout_rate", [{"name": "y", "op": "dropout", "input": "x", "rate": 1.0}], X, "y", ["(dropout)", "rate 1"]),
    ("output_padding",
     [{"name": "up", "op": "conv_transpose1d", "input": "x", "out": "c:2", "kernel": 3, "stride": 2,
       "output_padding": 2, "out_length": "l2"}], {"x": ["batch:B", "ch:3", "len:5"]}, "up",
     ["`up` (conv_transpose1d)", "output_padding 2 must be below stride"]),
    ("zero_size", [{"name": "y", "op": "linear", "input": "x", "out": "h:0"}], X, "y", ["size 0"]),
    ("unary_int", [{"name": "y", "op": "exp", "input": "x"}], {"x": (["a:3"], "i32")}, "y",
     ["(exp)", "needs a floating-point tensor", "[a=3] i32"]),
    ("slice_range", [{"name": "y", "op": "slice", "input": "x", "dim": "feat", "start": 2, "len": 2}], X, "y",
     ["(slice)", "slice [2, 4) is outside `feat` of size 3"]),
]


@pytest.mark.parametrize("layers,inputs,out,needles", [c[1:] for c in BAD_SPECS], ids=[c[0] for c in BAD_SPECS])
def test_bad_spec_raises_value_error(layers, inputs, out, needles):
    with pytest.raises(ValueError) as e:
        afro.Model(make_spec(layers, inputs, out))
    msg = str(e.value)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"


@pytest.mark.parametrize("layers,inputs,path", [
    ([{"name": "w", "op": "param", "shape": ["feat:4", "out:2"], "init": {"kind": "zeros"}},
      {"name": "enc.fc2", "op": "matmul", "inputs": ["x", "w"]}], X, "enc.fc2"),
    ([{"name": "mix", "op": "add", "inputs": ["x", "z"]}], {"x": ["batch:B", "feat:3"], "z": ["other:3"]}, "mix"),
], ids=["nested_matmul", "root_add"])
def test_bad_spec_error_names_the_layer_path(layers, inputs, path):
    with pytest.raises(ValueError) as e:
        afro.Model(make_spec(layers, inputs, path))
    assert f"spec error in `{path}`" in str(e.value), str(e.value)


def test_bad_toml_text():
    with pytest.raises(ValueError, match="spec error"):
        afro.Model("[model]\nname = \"m\"\n[[input]\n")


def test_model_needs_an_output():
    with pytest.raises(ValueError, match="outputs"):
        afro.Model("[model]\nname = \"m\"\n[[input]]\nname = \"x\"\nshape = [\"a:2\"]\n")


# ----------------------------------------------------------------------------------------------------
# call-time errors
# ----------------------------------------------------------------------------------------------------


def test_missing_input_names_input_and_model():
    b = mlp()
    with pytest.raises(KeyError) as e:
        b.model.apply(b.params, {"x": batch(2)["x"]})
    msg = str(e.value)
    assert "model `t` needs input `t`" in msg and "[batch=B, o=2] f32" in msg


def test_wrong_shape_names_input_and_both_shapes():
    b = mlp()
    with pytest.raises(ValueError) as e:
        b.model.apply(b.params, {"x": np.zeros((5, 4), np.float32), "t": np.zeros((5, 2), np.float32)})
    assert "input `x`: expected [batch=B, feat=3] f32, got shape [5, 4]" in str(e.value)
    with pytest.raises(ValueError, match="input `x`: expected .* got shape \\[5\\]"):
        b.model.apply(b.params, {"x": np.zeros(5, np.float32), "t": np.zeros((5, 2), np.float32)})


def test_inconsistent_symbol_between_inputs():
    b = mlp()
    with pytest.raises(ValueError) as e:
        b.model.apply(b.params, {"x": np.zeros((4, 3), np.float32), "t": np.zeros((3, 2), np.float32)})
    msg = str(e.value)
    assert "input `t`" in msg and "symbol B is 4 from an earlier input but 3 here" in msg


def test_wrong_input_dtype():
    b = mlp()
    with pytest.raises(ValueError, match="input `x`: expected dtype f32, got int32"):
        b.model.apply(b.params, {"x": np.zeros((2, 3), np.int32), "t": np.zeros((2, 2), np.float32)})


@pytest.mark.parametrize("train", [False, True])
def test_missing_rng_names_the_model(train):
    b = build([{"name": "z", "op": "random_normal", "dims": ["batch:B", "f:4"]},
               {"name": "y", "op": "add", "inputs": ["x", "z"]}], {"x": ["batch:B", "f:4"]}, "y")
    with pytest.raises(ValueError, match="model `t` draws random numbers: pass an rng key"):
        b.model.apply(b.params, b.inputs, train=train)


def test_dropout_needs_rng_only_in_training():
    b = build([{"name": "y", "op": "dropout", "input": "x", "rate": 0.5}], {"x": ["batch:B", "f:4"]}, "y")
    b.model.apply(b.params, b.inputs)  # eval: fine without a key
    with pytest.raises(ValueError, match="model `t` draws random numbers"):
        b.model.apply(b.params, b.inputs, train=True)


def test_parameter_errors():
    b = mlp()
    p = dict(b.params)
    del p["net.2.weight"]
    with pytest.raises(KeyError, match="missing parameter `net.2.weight`"):
        b.model.apply(p, b.inputs)
    p = dict(b.params, **{"net.0.bias": np.zeros(15, np.float32)})
    with pytest.raises(ValueError, match="parameter `net.0.bias`: expected \\[h=16\\] f32, got shape \\[15\\]"):
        b.model.apply(p, b.inputs)
    with pytest.raises(TypeError, match="params must be a dict"):
        b.model.apply([1, 2], b.inputs)
    with pytest.raises(TypeError, match="inputs must be a dict"):
        b.model.fn(b.params, [b.inputs["x"]])


def test_unknown_output_and_loss_names():
    spec = make_spec(MLP_LAYERS, MLP_INPUTS, {"pred": "net", "loss": "loss"})
    with pytest.raises(Exception, match="model `t` has no output `nope`"):
        afro.Model(spec, outputs=["nope"])
    m = afro.Model(spec)
    with pytest.raises(Exception, match="no output `zzz`"):
        m.loss_fn("zzz")
    with pytest.raises(Exception, match="loss output `pred` must be a float scalar"):
        m.loss_fn("pred")


# ----------------------------------------------------------------------------------------------------
# model files and introspection
# ----------------------------------------------------------------------------------------------------


def test_model_file():
    m, p = _mlp_file()
    assert m.param_count == 3 * 64 + 64 + 64 * 64 + 64 + 64 * 10 + 10
    assert sorted(m.input_names) == ["target", "x"]
    s = m.summary()
    assert "net.0.weight" in s and f"total parameters: {m.param_count}" in s
    out = m.apply(p, {"x": np.zeros((2, 3), np.float32), "target": np.zeros((2, 10), np.float32)})
    assert out["pred"].shape == (2, 10) and out["loss"].shape == ()


def test_init_is_deterministic_per_seed():
    b = build([{"name": "fc", "op": "linear", "input": "x", "out": "h:4"}], {"x": ["batch:B", "feat:3"]}, "fc")
    p0, p0b, p1 = b.model.init(0), b.model.init(0), b.model.init(1)
    for k in p0:
        np.testing.assert_array_equal(p0[k], p0b[k])
        assert not np.array_equal(p0[k], p1[k])
