"""Zoo models (`afro.zoo`) against independent float64 numpy renderings of their published definitions.

Checked:
  * point_transformer: the Point Transformer classification encoder (Zhao et al. 2021; LayerNorm in place of
    BatchNorm): stage-0 per-point MLP, farthest point sampling + kNN transition down, vector self-attention
    blocks with relative position encoding and grouped weights, mean pool and projection head; and that each
    batch element's embedding depends only on its own cloud.
  * dp3_pointnet: the DP3 PointNet encoder (per-point Linear-LN-ReLU stack, max pool, Linear + LayerNorm).
  * dynamo3d: the PointNet features per frame, the causal inverse (latent actions) and forward
    (predictions) transformers of DynaMo rendered from those features (pre-LN ViT blocks, fused qkv), and
    the cosine prediction loss.
  * afro: the loss does not depend on the rng key with the deterministic transformer FDM and does with the
    diffusion (DiT) FDM.

The references below are written from the published model definitions (and the parameter names and shapes
of the zoo models), not from the project's lowering; they run in float64 while the models run in f32.
Parameters are random (not the initialiser's zeros/ones) so every term contributes.
"""
import math

import jax
import numpy as np
import pytest

import afro
from conftest import assert_close, random_params

TOL = 1e-4

PT_CONFIG = "points = 32\nchannels = [8, 16]\nblocks = [1, 1]\nstride = 4\nneighbours = 4\nshare_planes = 4\nout = 8"

DYNAMO_CONFIG = """points = 16
frames = 4
d_act = 4
[encoder.pointnet]
widths = [8, 16]
out = 8
[inverse]
hidden = 16
depth = 1
heads = 2
mlp_ratio = 2
[forward]
hidden = 16
depth = 1
heads = 2
mlp_ratio = 2
"""


def afro_config(kind):
    # Top-level keys (points) must precede the tables in TOML.
    return f"""points = 16
[fdm]
kind = "{kind}"
hidden = 16
depth = 1
heads = 2
[encoder.pointnet]
widths = [8, 16]
out = 8
[idm]
hidden = [16]
d_act = 4
"""


# ----------------------------------------------------------------------------------------------------
# numpy building blocks (float64)
# ----------------------------------------------------------------------------------------------------


def f64(a):
    return np.asarray(a, dtype=np.float64)


def params64(model, seed, scale=0.5):
    return {k: f64(v) for k, v in random_params(model, seed, scale).items()}


def layer_norm(x, w, b, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def relu(x):
    return np.maximum(x, 0.0)


_erf = np.vectorize(math.erf)


def gelu_exact(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def softmax(x, axis):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def lin(p, name, x, bias=True):
    y = x @ p[f"{name}.weight"]
    return y + p[f"{name}.bias"] if bias else y


def ln(p, name, x, eps=1e-5):
    return layer_norm(x, p[f"{name}.weight"], p[f"{name}.bias"], eps)


# ----------------------------------------------------------------------------------------------------
# Point Transformer (one cloud at a time)
# ----------------------------------------------------------------------------------------------------


def sq_dists(a, b):
    """[m, n] squared euclidean distances, by explicit differences."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def farthest_point_sampling(pos, m):
    chosen = [0]
    mind = sq_dists(pos[:1], pos)[0]
    for _ in range(1, m):
        nxt = int(np.argmax(mind))  # first index on ties
        chosen.append(nxt)
        mind = np.minimum(mind, sq_dists(pos[nxt:nxt + 1], pos)[0])
    return np.array(chosen)


def knn(centres, pos, k):
    return np.argsort(sq_dists(centres, pos), axis=1, kind="stable")[:, :k]


def pt_transformer_layer(p, pre, y, pos, k, share):
    q = lin(p, f"{pre}.linear_q", y)
    kk = lin(p, f"{pre}.linear_k", y)
    v = lin(p, f"{pre}.linear_v", y)
    n, c = y.shape
    idx = knn(pos, pos, k)                                     # [n, k]
    rel = pos[idx] - pos[:, None, :]                           # p_j - p_i, [n, k, 3]
    delta = lin(p, f"{pre}.linear_p.3", relu(ln(p, f"{pre}.linear_p.1", lin(p, f"{pre}.linear_p.0", rel))))
    w = kk[idx] - q[:, None, :] + delta                        # [n, k, C]
    w = lin(p, f"{pre}.linear_w.2", relu(ln(p, f"{pre}.linear_w.0", w)))
    w = lin(p, f"{pre}.linear_w.5", relu(ln(p, f"{pre}.linear_w.3", w)))  # [n, k, C/s]
    w = softmax(w, axis=1)
    vals = v[idx] + delta                                      # [n, k, C]
    g = c // share
    out = np.zeros((n, c))
    for i in range(n):
        for ch in range(c):
            out[i, ch] = sum(vals[i, j, ch] * w[i, j, ch % g] for j in range(vals.shape[1]))
    return out


def pt_block(p, pre, x, pos, k, share):
    y = relu(ln(p, f"{pre}.norm1", lin(p, f"{pre}.linear1", x, bias=False)))
    y = pt_transformer_layer(p, f"{pre}.transformer", y, pos, k, share)
    y = relu(ln(p, f"{pre}.norm2", y))
    y = ln(p, f"{pre}.norm3", lin(p, f"{pre}.linear3", y, bias=False))
    return relu(y + x)


def pt_transition_down(p, pre, h, pos, stride, neighbours):
    n = pos.shape[0]
    m = n // stride
    centres = pos[farthest_point_sampling(pos, m)]
    idx = knn(centres, pos, min(neighbours, n))                # [m, k]; each centre is one of its neighbours
    grouped = np.concatenate([pos[idx] - centres[:, None, :], h[idx]], axis=-1)
    g = relu(ln(p, f"{pre}.norm", lin(p, f"{pre}.linear", grouped, bias=False)))
    return g.max(axis=1), centres


def point_transformer_ref(p, cloud, blocks, stride, neighbours, share):
    pos = cloud
    h = None
    for s, nblocks in enumerate(blocks):
        if s == 0:
            h = relu(ln(p, "encoder.enc0.0.norm", lin(p, "encoder.enc0.0.linear", pos, bias=False)))
        else:
            h, pos = pt_transition_down(p, f"encoder.enc{s}.0", h, pos, stride, neighbours)
        for i in range(1, nblocks + 1):
            h = pt_block(p, f"encoder.enc{s}.{i}", h, pos, min(neighbours, pos.shape[0]), share)
    z = lin(p, "encoder.final_projection.0", h.mean(axis=0))
    return ln(p, "encoder.final_projection.1", z)


def random_clouds(shape, seed):
    # Continuous random coordinates: no equal distances, so FPS and kNN have no ties.
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=shape).astype(np.float32)


@pytest.fixture(scope="module")
def point_transformer():
    return afro.zoo("point_transformer", PT_CONFIG)


def test_point_transformer_matches_reference(point_transformer):
    m = point_transformer
    params = random_params(m, seed=1)
    p64 = {k: f64(v) for k, v in params.items()}
    clouds = random_clouds((2, 32, 3), seed=2)
    z = np.asarray(m.apply(params, {"points": clouds})["z"])
    assert z.shape == (2, 8)
    ref = np.stack([point_transformer_ref(p64, f64(c), blocks=[1, 1], stride=4, neighbours=4, share=4)
                    for c in clouds])
    assert_close(z, ref, TOL, "point_transformer z")


def test_point_transformer_batch_elements_independent(point_transformer):
    m = point_transformer
    params = random_params(m, seed=3)
    clouds = random_clouds((2, 32, 3), seed=4)
    z = np.asarray(m.apply(params, {"points": clouds})["z"])
    moved = clouds.copy()
    moved[1] = random_clouds((32, 3), seed=5)
    z2 = np.asarray(m.apply(params, {"points": moved})["z"])
    np.testing.assert_array_equal(z2[0], z[0])
    assert not np.allclose(z2[1], z[1])


# ----------------------------------------------------------------------------------------------------
# DP3 PointNet
# ----------------------------------------------------------------------------------------------------


def pointnet_ref(p, clouds, n_layers, pre="encoder"):
    """clouds [..., N, 3] -> [..., out]."""
    h = clouds
    for i in range(n_layers):
        h = relu(ln(p, f"{pre}.mlp.{3 * i + 1}", lin(p, f"{pre}.mlp.{3 * i}", h)))
    h = h.max(axis=-2)
    return ln(p, f"{pre}.final_projection.1", lin(p, f"{pre}.final_projection.0", h))


def test_dp3_pointnet_matches_reference():
    m = afro.zoo("dp3_pointnet")
    params = random_params(m, seed=6)
    shapes = {k: tuple(v.shape) for k, v in params.items()}
    assert shapes["encoder.mlp.0.weight"] == (3, 64)
    assert shapes["encoder.mlp.3.weight"] == (64, 128)
    assert shapes["encoder.mlp.6.weight"] == (128, 256)
    assert shapes["encoder.final_projection.0.weight"] == (256, 64)
    clouds = random_clouds((3, 512, 3), seed=7)
    z = np.asarray(m.apply(params, {"points": clouds})["z"])
    assert z.shape == (3, 64)
    ref = pointnet_ref({k: f64(v) for k, v in params.items()}, f64(clouds), n_layers=3)
    assert_close(z, ref, TOL, "dp3_pointnet z")


# ----------------------------------------------------------------------------------------------------
# DynaMo-3D: causal inverse and forward transformers
# ----------------------------------------------------------------------------------------------------


def causal_vit(p, pre, x, heads, depth):
    """Pre-LN ViT blocks (timm layout) with a causal mask, then the final norm. x [T, H]."""
    t, hdim = x.shape
    hd = hdim // heads
    mask = np.tril(np.ones((t, t), dtype=bool))
    for blk in range(depth):
        b = f"{pre}.blocks.{blk}"
        h = ln(p, f"{b}.norm1", x, eps=1e-6)
        qkv = lin(p, f"{b}.attn.qkv", h)
        q, k, v = qkv[:, :hdim], qkv[:, hdim:2 * hdim], qkv[:, 2 * hdim:]
        outs = []
        for hh in range(heads):
            sl = slice(hh * hd, (hh + 1) * hd)
            logits = q[:, sl] @ k[:, sl].T / math.sqrt(hd)
            logits = np.where(mask, logits, -np.inf)
            outs.append(softmax(logits, axis=-1) @ v[:, sl])
        x = x + lin(p, f"{b}.attn.proj", np.concatenate(outs, axis=-1))
        h = ln(p, f"{b}.norm2", x, eps=1e-6)
        x = x + lin(p, f"{b}.mlp.fc2", gelu_exact(lin(p, f"{b}.mlp.fc1", h)))
    return ln(p, f"{pre}.norm", x, eps=1e-6)


def dynamo_ref(p, feats, heads, depth):
    """feats [T, Z] -> (latent actions [T-1, A], predictions [T-1, Z])."""
    tok = lin(p, "inverse.z_embedder", feats) + p["inverse.z_embedder_pos"]
    out = causal_vit(p, "inverse.transformer", tok, heads, depth)
    act = lin(p, "inverse.head", out[1:])
    tok = (lin(p, "forward.z_embedder", feats[:-1]) + p["forward.z_embedder_pos"]
           + lin(p, "forward.a_embedder", act))
    out = causal_vit(p, "forward.transformer", tok, heads, depth)
    return act, lin(p, "forward.head", out)


def test_dynamo3d_matches_reference():
    # The zoo's `attention` op (lowering/src/lower.rs) splits the last axis of q, k, v into
    # [heads, head_dim] contiguous chunks (head h = features h*hd .. (h+1)*hd), scales by 1/sqrt(head_dim)
    # and applies a lower-triangular (j <= i) mask when causal: the convention rendered here.
    m = afro.zoo("dynamo3d", DYNAMO_CONFIG)
    params = random_params(m, seed=8)
    p64 = {k: f64(v) for k, v in params.items()}
    obs = random_clouds((2, 4, 16, 3), seed=9)
    out = m.apply(params, {"obs": obs})
    feats = np.asarray(out["features"])
    assert feats.shape == (2, 4, 8)
    assert out["latent_action"].shape == (2, 3, 4)
    assert out["prediction"].shape == (2, 3, 8)
    assert np.ndim(out["loss_pred"]) == 0 and np.isfinite(float(out["loss_pred"]))

    assert_close(feats, pointnet_ref(p64, f64(obs), n_layers=2), TOL, "dynamo3d features")
    refs = [dynamo_ref(p64, f64(f), heads=2, depth=1) for f in feats]
    assert_close(out["latent_action"], np.stack([a for a, _ in refs]), TOL, "dynamo3d latent_action")
    assert_close(out["prediction"], np.stack([pr for _, pr in refs]), TOL, "dynamo3d prediction")

    # DynaMo's prediction loss: cosine distance between each prediction and the next frame's features,
    # averaged over batch and steps.
    pred, target = f64(out["prediction"]), f64(feats[:, 1:])
    cos = (pred * target).sum(-1) / (np.linalg.norm(pred, axis=-1) * np.linalg.norm(target, axis=-1))
    assert_close(out["loss_pred"], 1.0 - cos.mean(), TOL, "dynamo3d loss_pred")


# ----------------------------------------------------------------------------------------------------
# AFRO: determinism of the transformer FDM vs the diffusion FDM
# ----------------------------------------------------------------------------------------------------


def afro_losses(kind):
    m = afro.zoo("afro", afro_config(kind))
    params = random_params(m, seed=10, scale=0.3)
    rng = np.random.default_rng(11)
    inputs = {"obs_t": rng.uniform(-1, 1, (4, 16, 3)).astype(np.float32),
              "obs_tk": rng.uniform(-1, 1, (4, 16, 3)).astype(np.float32)}
    return [float(m.apply(params, inputs, rng=jax.random.key(s))["loss"]) for s in (0, 1)]


def test_afro_transformer_fdm_is_deterministic():
    a, b = afro_losses("transformer")
    assert np.isfinite(a)
    assert a == b


def test_afro_dit_fdm_depends_on_rng():
    a, b = afro_losses("dit")
    assert np.isfinite(a) and np.isfinite(b)
    assert a != b
