//! The DP3 / Diffusion Policy 1-D conditional U-Net over action sequences, and the DP3 observation encoder.
//!
//! Layout follows diffusion_policy's ConditionalUnet1D (parameter names included): a sinusoidal step embedding
//! (128, [sin, cos], freq exp(-ln(1e4) i/63)) -> Linear(128, 512) - Mish - Linear(512, 128); the condition is
//! [step embedding, global observation feature]. Down path: per level two conditional residual blocks and a
//! Conv1d(k3, s2) downsample (not after the last level); two mid blocks; up path: concat the skip, two blocks,
//! ConvTranspose1d(k4, s2) upsample; final Conv1dBlock + Conv1d(k1). A residual block is
//! Conv1dBlock (Conv1d k5, GroupNorm 8, Mish) -> FiLM (h * scale + bias from Mish-Linear of the condition)
//! -> Conv1dBlock, plus a 1x1 conv residual when the channel count changes.

use afro_dsl::{Activation, Dim, LinearInit, ModelBuilder, Result, SinCosOrder, SpecError, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UnetConfig {
    pub down_dims: Vec<usize>,
    pub kernel: usize,
    pub groups: usize,
    pub step_embed: usize,
}

impl Default for UnetConfig {
    fn default() -> Self {
        UnetConfig { down_dims: vec![512, 1024, 2048], kernel: 5, groups: 8, step_embed: 128 }
    }
}

fn ch(n: usize) -> Dim {
    Dim::new("ch", n)
}

/// Conv1d(k, padding k/2) -> GroupNorm -> Mish, on `[batch, ch, len]`.
fn conv_block(b: &mut ModelBuilder, name: &str, x: &Tensor, out: usize, cfg: &UnetConfig) -> Result<Tensor> {
    let len = x.last_dim().name;
    b.scoped(name, |b| {
        b.scoped("block", |b| {
            let h = b.conv1d("0", x, ch(out), cfg.kernel, 1, cfg.kernel / 2, &len)?;
            let h = b.group_norm("1", &h, cfg.groups, 1e-5)?;
            b.activation(Activation::Mish, &h)
        })
    })
}

/// diffusion_policy's ConditionalResidualBlock1D with FiLM scale and bias.
fn res_block(
    b: &mut ModelBuilder,
    name: &str,
    x: &Tensor,
    cond: &Tensor,
    out: usize,
    cfg: &UnetConfig,
) -> Result<Tensor> {
    let c_in = x.ty.dims[x.ty.rank() - 2].size.known().unwrap_or(0);
    b.scoped(name, |b| {
        let h = b.scoped("blocks", |b| conv_block(b, "0", x, out, cfg))?;
        let embed = b.scoped("cond_encoder", |b| {
            let m = b.activation(Activation::Mish, cond)?;
            b.linear("1", &m, Dim::new("film", 2 * out), LinearInit::Torch, true)
        })?;
        let parts = b.split(&embed, "film", 2)?;
        let film_dims = vec![x.ty.dims[0].clone(), ch(out), Dim::new("one", 1)];
        let scale = b.reshape(&parts[0], film_dims.clone())?;
        let bias = b.reshape(&parts[1], film_dims)?;
        let h = b.mul(&h, &scale)?;
        let h = b.add(&h, &bias)?;
        let h = b.scoped("blocks", |b| conv_block(b, "1", &h, out, cfg))?;
        let res =
            if c_in == out { x.clone() } else { b.conv1d("residual_conv", x, ch(out), 1, 1, 0, &x.last_dim().name)? };
        b.add(&h, &res)
    })
}

/// Predicts the clean action sequence `[batch, horizon, act]` from noisy actions, the diffusion step
/// `t [batch]` and the global condition `cond [batch, c]`.
pub fn conditional_unet1d(
    b: &mut ModelBuilder,
    name: &str,
    sample: &Tensor,
    t: &Tensor,
    global_cond: &Tensor,
    cfg: &UnetConfig,
) -> Result<Tensor> {
    if sample.ty.rank() != 3 || cfg.down_dims.is_empty() {
        return Err(SpecError::op(&b.path(), "unet", format!("needs sample [batch, horizon, act], got {}", sample.ty)));
    }
    let (batch, horizon, act) = (sample.ty.dims[0].clone(), sample.ty.dims[1].clone(), sample.ty.dims[2].clone());
    let act_n = act.size.known().unwrap_or(0);
    b.scoped(name, |b| {
        let t = if t.ty.dtype.is_float() { t.clone() } else { b.cast(t, afro_dsl::DType::F32)? };
        let temb = b.scoped("diffusion_step_encoder", |b| {
            let e = b.sinusoidal(&t, Dim::new("cond", cfg.step_embed), SinCosOrder::SinCos, 1)?;
            let h = b.linear("1", &e, Dim::new("step_hidden", 4 * cfg.step_embed), LinearInit::Torch, true)?;
            let h = b.activation(Activation::Mish, &h)?;
            b.linear("3", &h, Dim::new("cond", cfg.step_embed), LinearInit::Torch, true)
        })?;
        let gdims = vec![batch.clone(), Dim::new("cond", global_cond.last_dim().size.known().unwrap_or(0))];
        let g = b.reshape(global_cond, gdims)?;
        let cond = b.concat(&[&temb, &g], "cond")?;

        // [batch, horizon, act] -> [batch, ch=act, len0]
        let x = b.transpose(sample, &[&batch.name, &act.name, &horizon.name])?;
        let len0 = horizon.size.known().unwrap_or(0);
        let mut x = b.reshape(&x, vec![batch.clone(), ch(act_n), Dim::new("len0", len0)])?;
        let levels = cfg.down_dims.len();
        let mut skips = vec![];
        b.scoped("down_modules", |b| {
            for (i, &out) in cfg.down_dims.iter().enumerate() {
                b.scoped(&i.to_string(), |b| {
                    x = res_block(b, "0", &x, &cond, out, cfg)?;
                    x = res_block(b, "1", &x, &cond, out, cfg)?;
                    skips.push(x.clone());
                    if i + 1 < levels {
                        x = b.scoped("2", |b| b.conv1d("conv", &x, ch(out), 3, 2, 1, &format!("len{}", i + 1)))?;
                    }
                    Ok(())
                })?;
            }
            Ok(())
        })?;
        let mid = *cfg.down_dims.last().unwrap();
        b.scoped("mid_modules", |b| {
            x = res_block(b, "0", &x, &cond, mid, cfg)?;
            x = res_block(b, "1", &x, &cond, mid, cfg)?;
            Ok(())
        })?;
        b.scoped("up_modules", |b| {
            for (j, level) in (0..levels - 1).rev().enumerate() {
                let out = cfg.down_dims[level];
                b.scoped(&j.to_string(), |b| {
                    let skip = skips.pop().expect("one skip per level");
                    x = b.concat(&[&x, &skip], "ch")?;
                    x = res_block(b, "0", &x, &cond, out, cfg)?;
                    x = res_block(b, "1", &x, &cond, out, cfg)?;
                    let len = format!("len{level}");
                    x = b.scoped("2", |b| b.conv_transpose1d("conv", &x, ch(out), 4, 2, 1, 0, &len))?;
                    Ok(())
                })?;
            }
            Ok(())
        })?;
        let first = cfg.down_dims[0];
        let y = b.scoped("final_conv", |b| {
            let h = conv_block(b, "0", &x, first, cfg)?;
            b.conv1d("1", &h, ch(act_n), 1, 1, 0, "len0")
        })?;
        // back to [batch, horizon, act]
        let y = b.reshape(&y, vec![batch.clone(), act.clone(), horizon.clone()])?;
        b.transpose(&y, &[&batch.name, &horizon.name, &act.name])
    })
}
