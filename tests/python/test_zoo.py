"""Zoo models (`afro.zoo`) against independent float64 numpy renderings of their published definitions.

Checked:
  * point_transformer: the Point Transformer classification encoder (Zhao et al. 2021; LayerNorm in place of
    BatchNorm): stage-0 per-point MLP, farthest point sampling + kNN transition down, vector self-attention
    blocks with relative position encoding and grouped weights, mean pool and projection head; and that each
    batch element's embedding depends only on its own cloud.
  * dp3_pointnet: the DP3 PointNet encoder (per-point Linear-LN-ReLU stack, max pool, Linear + LayerNorm).
  * unet: the policy's ConditionalUnet1D (diffusion_policy's, with DP3's FiLM condition): sinusoidal step
    embedding and its MLP, Conv1d-GroupNorm-Mish blocks, FiLM scale and bias, residual 1x1 convs, the down,
    mid and up paths with their skips, Downsample1d / Upsample1d and the final conv, over three levels.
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
from conftest import assert_close, conv1d_ref, conv_transpose1d_ref, random_params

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
# The policy's ConditionalUnet1D (diffusion_policy / DP3, FiLM scale and bias)
# ----------------------------------------------------------------------------------------------------

UNET_DIMS, UNET_KERNEL, UNET_GROUPS, UNET_EMBED = [8, 16, 32], 5, 2, 8
UNET_CONFIG = f"down_dims = {UNET_DIMS}\nkernel = {UNET_KERNEL}\ngroups = {UNET_GROUPS}\nstep_embed = {UNET_EMBED}"


def mish(x):
    return x * np.tanh(np.logaddexp(0.0, x))


def group_norm(x, w, b, groups, eps=1e-5):
    """torch.nn.GroupNorm on [n, c, len]: statistics over each group's channels and all positions."""
    n, c, length = x.shape
    g = x.reshape(n, groups, c // groups * length)
    g = (g - g.mean(-1, keepdims=True)) / np.sqrt(g.var(-1, keepdims=True) + eps)
    return g.reshape(n, c, length) * w[None, :, None] + b[None, :, None]


def unet_ref(p, sample, t, global_cond, down_dims, kernel, groups, step_embed):
    """diffusion_policy's ConditionalUnet1D (DP3's `film` condition) written out: sample [n, horizon, act],
    t [n], global_cond [n, g] -> the prediction [n, horizon, act]."""
    half = step_embed // 2
    freqs = np.exp(-math.log(1e4) * np.arange(half) / (half - 1))  # SinusoidalPosEmb: [sin, cos]
    e = t[:, None] * freqs[None, :]
    temb = np.concatenate([np.sin(e), np.cos(e)], -1)
    temb = lin(p, "unet.diffusion_step_encoder.3", mish(lin(p, "unet.diffusion_step_encoder.1", temb)))
    cond = np.concatenate([temb, global_cond], -1)

    def conv(name, x, stride, padding):
        return conv1d_ref(x, p[f"{name}.weight"], p[f"{name}.bias"], stride, padding)

    def conv_block(pre, x):  # Conv1dBlock: Conv1d(k, padding k // 2) - GroupNorm - Mish
        h = conv(f"{pre}.block.0", x, 1, kernel // 2)
        return mish(group_norm(h, p[f"{pre}.block.1.weight"], p[f"{pre}.block.1.bias"], groups))

    def res_block(pre, x):  # ConditionalResidualBlock1D with cond_predict_scale: FiLM out * scale + bias
        out = conv_block(f"{pre}.blocks.0", x)
        embed = lin(p, f"{pre}.cond_encoder.1", mish(cond))
        c = out.shape[1]
        out = embed[:, :c, None] * out + embed[:, c:, None]
        out = conv_block(f"{pre}.blocks.1", out)
        skip = conv(f"{pre}.residual_conv", x, 1, 0) if f"{pre}.residual_conv.weight" in p else x
        return out + skip

    x = sample.transpose(0, 2, 1)  # 'b h t -> b t h': channels are the action's
    levels = len(down_dims)
    h = []
    for i in range(levels):  # two blocks, keep the skip, Downsample1d (Conv1d k3 s2 p1) but after the last
        x = res_block(f"unet.down_modules.{i}.1", res_block(f"unet.down_modules.{i}.0", x))
        h.append(x)
        if i < levels - 1:
            x = conv(f"unet.down_modules.{i}.2.conv", x, 2, 1)
    for i in range(2):
        x = res_block(f"unet.mid_modules.{i}", x)
    for i in range(levels - 1):  # reversed(in_out[1:]): the first level's skip is never used
        x = np.concatenate([x, h.pop()], axis=1)
        x = res_block(f"unet.up_modules.{i}.1", res_block(f"unet.up_modules.{i}.0", x))
        name = f"unet.up_modules.{i}.2.conv"  # Upsample1d: ConvTranspose1d(k4, s2, p1)
        x = conv_transpose1d_ref(x, p[f"{name}.weight"], p[f"{name}.bias"], 2, 1, 0)
    x = conv("unet.final_conv.1", conv_block("unet.final_conv.0", x), 1, 0)
    return x.transpose(0, 2, 1)


def test_conditional_unet1d_matches_reference():
    m = afro.zoo("unet", UNET_CONFIG)
    params = random_params(m, seed=12, scale=0.3)
    shapes = {k: tuple(v.shape) for k, v in params.items()}
    # The up path's first block takes the deepest level twice over (its output and its skip); the second
    # level's skip joins the next, and the first level's is left unused, as in diffusion_policy.
    assert shapes["unet.up_modules.0.0.blocks.0.block.0.weight"] == (16, 64, UNET_KERNEL)
    assert shapes["unet.up_modules.1.0.blocks.0.block.0.weight"] == (8, 32, UNET_KERNEL)
    assert "unet.up_modules.2.0.blocks.0.block.0.weight" not in shapes
    rng = np.random.default_rng(13)
    n = 3
    inputs = {"sample": rng.standard_normal((n, 16, 4)).astype(np.float32),
              "t": np.array([0, 37, 99], np.int32),
              "global_cond": rng.standard_normal((n, 256)).astype(np.float32)}
    pred = np.asarray(m.apply(params, inputs)["pred"])
    assert pred.shape == (n, 16, 4)
    ref = unet_ref({k: f64(v) for k, v in params.items()}, f64(inputs["sample"]), f64(inputs["t"]),
                   f64(inputs["global_cond"]), UNET_DIMS, UNET_KERNEL, UNET_GROUPS, UNET_EMBED)
    assert_close(pred, ref, TOL, "unet pred")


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


# ----------------------------------------------------------------------------------------------------
# Point-MAE and PointDif: patches, masks, Chamfer distance, the diffusion target
# ----------------------------------------------------------------------------------------------------

PATCH_CONFIG = """points = 32
frames = 2
groups = 8
patch_size = 4
[encoder.pointnet]
widths = [8, 16]
out = 8
"""

MAE_CONFIG = PATCH_CONFIG.replace("groups = 8", "groups = 8\nmask_ratio = 0.5\npos_hidden = 8") + """[decoder]
hidden = 16
depth = 2
heads = 2
mlp_ratio = 2
"""

DIF_CONFIG = PATCH_CONFIG.replace(
    "groups = 8",
    "groups = 8\nmask_ratio = 0.75\ncondition_hidden = [8]\ncondition = 6\nwidths = [8, 8]\ntimesteps = 40\n"
    "intervals = 4\nbeta_start = 0.001\nbeta_end = 0.2")


def patches_ref(cloud, groups, size):
    """cloud [N, 3] -> centres [G, 3], patch points [G, K, 3] (farthest points from point 0, kNN around each)."""
    centres = cloud[farthest_point_sampling(cloud, groups)]
    return centres, cloud[knn(centres, cloud, size)]


def chamfer_ref(x, y, l1=False):
    """Mean over leading dims of Chamfer(x [.., a, 3], y [.., b, 3]) by explicit differences."""
    d = ((x[..., :, None, :] - y[..., None, :, :]) ** 2).sum(-1)
    if l1:
        d = np.sqrt(d)
        return (d.min(-1).mean() + d.min(-2).mean()) / 2
    return d.min(-1).mean() + d.min(-2).mean()


def vit_block(p, b, x, heads):
    """One pre-LN ViT block (timm layout), no mask. x [T, H]."""
    t, hdim = x.shape
    hd = hdim // heads
    h = ln(p, f"{b}.norm1", x, eps=1e-6)
    qkv = lin(p, f"{b}.attn.qkv", h)
    q, k, v = qkv[:, :hdim], qkv[:, hdim:2 * hdim], qkv[:, 2 * hdim:]
    outs = [softmax(q[:, s] @ k[:, s].T / math.sqrt(hd), axis=-1) @ v[:, s]
            for s in (slice(i * hd, (i + 1) * hd) for i in range(heads))]
    x = x + lin(p, f"{b}.attn.proj", np.concatenate(outs, axis=-1))
    h = ln(p, f"{b}.norm2", x, eps=1e-6)
    return x + lin(p, f"{b}.mlp.fc2", gelu_exact(lin(p, f"{b}.mlp.fc1", h)))


def check_masks(masked, visible, groups, n_masked):
    """Each sample's masked and visible lists partition the patches."""
    for m, v in zip(masked.reshape(-1, n_masked), visible.reshape(-1, groups - n_masked)):
        assert sorted(np.concatenate([m, v]).tolist()) == list(range(groups)), (m, v)


def masked_baseline(name, config, seed, rng, n_masked, groups=8):
    """The zoo model `name` on random clouds [2, 2, 32, 3]: the model, its parameters (as drawn and as f64), the
    clouds, its outputs and its patch masks, checked to partition the `groups` patches with `n_masked` masked."""
    m = afro.zoo(name, config)
    params = random_params(m, seed=seed, scale=0.3)
    obs = random_clouds((2, 2, 32, 3), seed=seed + 1)
    out = m.apply(params, {"obs": obs}, rng=jax.random.key(rng))
    masked, visible = np.asarray(out["masked"]), np.asarray(out["visible"])
    assert masked.shape == (2, 2, n_masked) and visible.shape == (2, 2, groups - n_masked)
    check_masks(masked, visible, groups, n_masked)
    return m, params, {k: f64(v) for k, v in params.items()}, obs, out, masked, visible


def test_point_mae_matches_reference():
    m, params, p, obs, out, masked, visible = masked_baseline("point_mae", MAE_CONFIG, 12, 5, 4)  # floor(0.5 * 8) masked
    feats, target, rec = (f64(out[k]) for k in ("features", "target", "reconstruction"))
    for i in np.ndindex(2, 2):
        cloud = f64(obs[i])
        centres, pts = patches_ref(cloud, 8, 4)
        assert_close(out["centres"][i], centres, TOL, "point_mae centres")
        mi, vi = masked[i], visible[i]
        # The target: the masked patches' points relative to their centres.
        assert_close(target[i], pts[mi] - centres[mi][:, None, :], TOL, "point_mae target")
        # The encoder sees only the visible patches' points.
        assert_close(feats[i], pointnet_ref(p, pts[vi].reshape(-1, 3), n_layers=2), TOL, "point_mae features")
        # Decoder: [Linear(z)] + [mask token per masked patch], centre embeddings added before every block.
        pos = lin(p, "decoder.pos_embed.2", gelu_exact(lin(p, "decoder.pos_embed.0", centres[mi])))
        pos = np.concatenate([np.zeros((1, 16)), pos])
        x = np.concatenate([lin(p, "decoder.z_embedder", feats[i])[None], np.tile(p["decoder.mask_token"], (4, 1))])
        for blk in range(2):
            x = vit_block(p, f"decoder.blocks.{blk}", x + pos, heads=2)
        x = ln(p, "decoder.norm", x, eps=1e-6)[1:]
        assert_close(rec[i], lin(p, "decoder.head", x).reshape(4, 4, 3), TOL, "point_mae reconstruction")
    # The loss: Chamfer-L2 (squared distances, both directions' means summed) per masked patch, averaged.
    assert_close(out["loss"], chamfer_ref(rec, target), TOL, "point_mae loss")
    # Another key draws another mask.
    other = np.asarray(m.apply(params, {"obs": obs}, rng=jax.random.key(6))["masked"])
    assert any(set(a) != set(b) for a, b in zip(other.reshape(-1, 4), masked.reshape(-1, 4)))


def test_point_mae_chamfer_l1_and_block_masks():
    m = afro.zoo("point_mae", MAE_CONFIG.replace("mask_ratio = 0.5", 'mask_ratio = 0.5\nmask = "block"\nloss = "l1"'))
    params = random_params(m, seed=14, scale=0.3)
    obs = random_clouds((3, 2, 32, 3), seed=15)
    out = m.apply(params, {"obs": obs}, rng=jax.random.key(7))
    rec, target = f64(out["reconstruction"]), f64(out["target"])
    assert_close(out["loss"], chamfer_ref(rec, target, l1=True), TOL, "point_mae chamfer l1")
    masked, centres = np.asarray(out["masked"]), f64(out["centres"])
    check_masks(masked, np.asarray(out["visible"]), 8, 4)
    # A block: the masked patches are the 4 nearest centres of one of them (the drawn seed).
    for i in np.ndindex(3, 2):
        mi = set(masked[i].tolist())
        blocks = [set(np.argsort(sq_dists(centres[i][j:j + 1], centres[i])[0])[:4].tolist()) for j in mi]
        assert mi in blocks, (mi, blocks)


def pointdif_generator_ref(p, x, ctx, widths):
    """Concat-squash layers on x [N, 3] with context ctx [C], leaky ReLU between; the residual x + out."""
    h = x
    for i in range(len(widths) + 1):
        pre = f"generator.{i}"
        gate = 1.0 / (1.0 + np.exp(-lin(p, f"{pre}.gate", ctx)))
        h = lin(p, f"{pre}.layer", h) * gate + lin(p, f"{pre}.bias", ctx, bias=False)
        if i < len(widths):
            h = np.where(h > 0, h, 0.01 * h)
    return x + h


def test_pointdif_matches_reference():
    m, params, p, obs, out, masked, visible = masked_baseline("pointdif", DIF_CONFIG, 16, 8, 6)  # floor(0.75 * 8) masked
    t = np.asarray(out["t"])
    # Recurrent uniform sampling: noising i of every cloud draws its step from the i-th tenth.. of 1..40.
    assert t.shape == (2, 2, 4)
    for i in range(4):
        assert ((t[..., i] >= 1 + 10 * i) & (t[..., i] < 1 + 10 * (i + 1))).all(), t
    # The schedule: beta_0 = 0, then 40 betas linear from 0.001 to 0.2; the cloud noised at each step.
    betas = np.concatenate([[0.0], np.linspace(0.001, 0.2, 40)])
    abar = np.cumprod(1.0 - betas)
    noise, noisy, pred, feats = (f64(out[k]) for k in ("noise", "noisy", "prediction", "features"))
    x0 = f64(obs)[:, :, None]
    a = abar[t][..., None, None]
    assert_close(noisy, np.sqrt(a) * x0 + np.sqrt(1.0 - a) * noise, TOL, "pointdif noisy cloud")
    for i in np.ndindex(2, 2):
        _, pts = patches_ref(f64(obs[i]), 8, 4)
        assert_close(feats[i], pointnet_ref(p, pts[visible[i]].reshape(-1, 3), n_layers=2), TOL, "pointdif z")
        c = lin(p, "condition.out", relu(lin(p, "condition.0", feats[i])))
        for s in range(4):
            beta = betas[t[i][s]]
            ctx = np.concatenate([c, [beta, math.sin(beta), math.cos(beta)]])
            ref = pointdif_generator_ref(p, noisy[i][s], ctx, [8, 8])
            assert_close(pred[i][s], ref, TOL, "pointdif prediction")
    # The loss: mean squared error to the added noise.
    assert_close(out["loss"], ((pred - noise) ** 2).mean(), TOL, "pointdif loss")


def test_pointdif_uniform_sampling_covers_all_steps():
    m = afro.zoo("pointdif", DIF_CONFIG.replace("intervals = 4", 'intervals = 4\nsampling = "uniform"'))
    params = random_params(m, seed=18, scale=0.3)
    obs = random_clouds((16, 2, 32, 3), seed=19)
    t = np.asarray(m.apply(params, {"obs": obs}, rng=jax.random.key(9))["t"])
    assert t.min() >= 1 and t.max() <= 40
    # Unlike recurrent sampling, the first noising is not confined to 1..10.
    assert (t[..., 0] > 10).any(), t[..., 0]
