#!/usr/bin/env python3
"""Why the lowering builds 1-D convolutions from K strided slices and one contraction (lowering/src/lower.rs,
`conv`): XLA's own convolution (lax.conv_general_dilated) against that form, forward and gradient, at the
DP3 U-Net's layer shapes (batch 32; length 16, 8, 4 as the U-Net halves the horizon; kernel 5). Prints ms per call
and the ratio lax / contraction on this machine's default JAX backend. Run with the project's Python:
    source scripts/env.sh && $AFRO_PY scripts/bench-conv.py
"""
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def ms(f, args, n=10):
    jax.block_until_ready(f(*args))
    t0 = time.perf_counter()
    for _ in range(n):
        jax.block_until_ready(f(*args))
    return (time.perf_counter() - t0) / n * 1e3


def native(x, w):
    k = w.shape[-1]
    return lax.conv_general_dilated(x, w, (1,), [(k // 2, k // 2)], dimension_numbers=("NCH", "OIH", "NCH"))


def contraction(x, w):
    k, length = w.shape[-1], x.shape[-1]
    xp = jnp.pad(x, ((0, 0), (0, 0), (k // 2, k // 2)))
    cols = jnp.stack([xp[:, :, j:j + length] for j in range(k)], axis=2)
    return jnp.einsum("nckl,ock->nol", cols, w)


def main():
    rng = np.random.default_rng(0)
    print(f"backend {jax.default_backend()}, batch 32, kernel 5")
    print("| channels | length | lax fwd ms | contraction fwd ms | ratio | lax grad ms | contraction grad ms | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for c, length in [(64, 16), (128, 8), (256, 4), (512, 4), (256, 2)]:
        x = jnp.asarray(rng.normal(size=(32, c, length)), jnp.float32)
        w = jnp.asarray(rng.normal(size=(c, c, 5)) / np.sqrt(5 * c), jnp.float32)
        np.testing.assert_allclose(np.asarray(native(x, w)), np.asarray(contraction(x, w)), rtol=2e-4, atol=2e-4)
        row = [c, length]
        for make in (lambda f: jax.jit(f), lambda f: jax.jit(jax.grad(lambda x, w: jnp.sum(f(x, w) ** 2), (0, 1)))):
            a, b = ms(make(native), (x, w)), ms(make(contraction), (x, w))
            row += [f"{a:.2f}", f"{b:.2f}", f"{a / b:.1f}x"]
        print("| " + " | ".join(map(str, row)) + " |", flush=True)


if __name__ == "__main__":
    main()
