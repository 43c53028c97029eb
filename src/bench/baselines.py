"""Hand-written JAX versions of the benchmarked specs, and the timing loop shared by both sides.

These are the baselines of `afro bench lowering`: the same functions written directly in jax.numpy, reading
the same parameter dict (same names and layouts) as the lowered specs, so outputs can be compared exactly.
"""
import math
import time

import jax
import jax.numpy as jnp
import optax


def mlp_apply(params, x):
    h = x
    for i in (0, 2, 4):
        h = h @ params[f"net.{i}.weight"] + params[f"net.{i}.bias"]
        if i != 4:
            h = jax.nn.gelu(h, approximate=False)
    return h


def mlp_loss(params, batch):
    pred = mlp_apply(params, batch["x"])
    return jnp.mean((pred - batch["target"]) ** 2)


def _layer_norm(x, eps):
    # Statistics in f32 whatever the compute dtype, as in the lowering.
    x32 = x.astype(jnp.float32)
    mean = x32.mean(-1, keepdims=True)
    var = ((x32 - mean) ** 2).mean(-1, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


def dit_block_apply(params, x, c, heads):
    p = lambda n: params["block." + n]
    b, t, h = x.shape
    mod = jax.nn.silu(c) @ p("adaLN_modulation.1.weight") + p("adaLN_modulation.1.bias")
    shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = [m[:, None, :] for m in jnp.split(mod, 6, axis=-1)]
    a_in = _layer_norm(x, 1e-6) * (1 + scale_msa) + shift_msa
    qkv = a_in @ p("attn.qkv.weight") + p("attn.qkv.bias")
    q, k, v = [z.reshape(b, t, heads, h // heads) for z in jnp.split(qkv, 3, axis=-1)]
    w = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(h // heads), axis=-1)
    att = jnp.einsum("bhqk,bkhd->bqhd", w, v).reshape(b, t, h)
    x = x + gate_msa * (att @ p("attn.proj.weight") + p("attn.proj.bias"))
    m_in = _layer_norm(x, 1e-6) * (1 + scale_mlp) + shift_mlp
    f = jax.nn.gelu(m_in @ p("mlp.fc1.weight") + p("mlp.fc1.bias"), approximate=True)
    return x + gate_mlp * (f @ p("mlp.fc2.weight") + p("mlp.fc2.bias"))


def dit_block_loss(params, batch, heads):
    y = dit_block_apply(params, batch["x"], batch["c"], heads)
    return jnp.mean((y - batch["target"]) ** 2)


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def _mixed(f, dtype):
    """f run in `dtype` (parameters and inputs cast at entry), results back in f32: the usual mixed precision."""
    if dtype == "float32":
        return f
    return lambda params, inputs: _cast(f(_cast(params, dtype), _cast(inputs, dtype)), jnp.float32)


def make_forward(case, heads, dtype="float32"):
    if case == "mlp":
        f = lambda params, inputs: {"pred": mlp_apply(params, inputs["x"])}
    else:
        f = lambda params, inputs: {"y": dit_block_apply(params, inputs["x"], inputs["c"], heads)}
    return jax.jit(_mixed(f, dtype))


def make_train_step(case, heads, tx, dtype="float32"):
    loss_fn = mlp_loss if case == "mlp" else (lambda p, b: dit_block_loss(p, b, heads))
    loss_fn = _mixed(loss_fn, dtype)

    def step(params, opt_state, batch, rng):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        # The same metrics as the lowered step, so both sides do the same work.
        return optax.apply_updates(params, updates), opt_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}

    return jax.jit(step, donate_argnums=(0, 1))


def time_forward(f, params, inputs, iters):
    """Seconds per call of f(params, inputs), after the caller's warm-up."""
    jax.block_until_ready(f(params, inputs))
    t0 = time.perf_counter()
    for _ in range(iters):
        out = f(params, inputs)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / iters


def time_step(step, params, opt_state, batch, rng, iters):
    """Seconds per train step; returns (seconds, params, opt_state) since the buffers are donated."""
    params, opt_state, m = step(params, opt_state, batch, rng)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(iters):
        params, opt_state, m = step(params, opt_state, batch, rng)
    jax.block_until_ready((params, m))
    return (time.perf_counter() - t0) / iters, params, opt_state


def copy_tree(tree):
    return jax.tree_util.tree_map(lambda a: jnp.array(a, copy=True), tree)


def cost(f, *args):
    """(flops, bytes accessed) of the compiled program, from XLA's cost analysis (machine-independent counts)."""
    ca = f.lower(*args).compile().cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return float(ca.get("flops", float("nan"))), float(ca.get("bytes accessed", float("nan")))
