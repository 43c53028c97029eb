//! The DP3-style diffusion policy objective on a (frozen, fine-tuned or from-scratch) point-cloud encoder.
//!
//! Observation: per observed step, the 64-d point-cloud feature and a state MLP Linear(d, 64)-ReLU-Linear(64, 64)
//! (128 per step, 2 steps -> global condition 256). The U-Net denoises the 16-step action sequence, trained
//! with the 'sample' objective: MSE(unet(add_noise(a, eps, t), t, cond), a) with t ~ U{0..steps-1}.

use crate::diffusion::{add_noise, squared_cosine_alphas_cumprod};
use crate::pointnet::{dp3_pointnet, PointNetConfig};
use crate::unet::{conditional_unet1d, UnetConfig};
use afro_dsl::{Activation, DType, Dim, Graph, LinearInit, ModelBuilder, Result, SpecError};
use serde::{Deserialize, Serialize};

/// How the encoder takes part in policy training.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderMode {
    /// Pretrained and frozen (AFRO's protocol).
    Frozen,
    /// Pretrained and trained with the policy (its own learning rate is a pipeline setting).
    Finetune,
    /// Randomly initialised and trained with the policy (DP3).
    Scratch,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    pub points: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    pub horizon: usize,
    pub obs_steps: usize,
    pub encoder: PointNetConfig,
    pub encoder_mode: EncoderMode,
    pub state_hidden: usize,
    pub unet: UnetConfig,
    pub diffusion_steps: usize,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            points: 512,
            state_dim: 9,
            action_dim: 4,
            horizon: 16,
            obs_steps: 2,
            encoder: PointNetConfig::default(),
            encoder_mode: EncoderMode::Frozen,
            state_hidden: 64,
            unet: UnetConfig::default(),
            diffusion_steps: 100,
        }
    }
}

/// Inputs `point_cloud [batch, obs_steps, points, xyz]`, `agent_pos [batch, obs_steps, state]`,
/// `action [batch, horizon, act]`; outputs `loss`.
pub fn policy_objective(cfg: &PolicyConfig) -> Result<Graph> {
    if !cfg.horizon.is_multiple_of(1 << (cfg.unet.down_dims.len().saturating_sub(1))) {
        return Err(SpecError::Spec(format!(
            "policy: horizon {} must be divisible by 2^(levels-1) for the U-Net's down/up sampling",
            cfg.horizon
        )));
    }
    let mut b = ModelBuilder::new("dp3_policy");
    b.example_dim("B", 128);
    let bd = Dim::sym("batch", "B");
    let steps = Dim::new("obs_steps", cfg.obs_steps);
    let pc = b.input_f32(
        "point_cloud",
        vec![bd.clone(), steps.clone(), Dim::new("points", cfg.points), Dim::new("xyz", 3)],
    )?;
    let pos = b.input_f32("agent_pos", vec![bd.clone(), steps.clone(), Dim::new("state", cfg.state_dim)])?;
    let action =
        b.input_f32("action", vec![bd.clone(), Dim::new("horizon", cfg.horizon), Dim::new("act", cfg.action_dim)])?;

    let z = match cfg.encoder_mode {
        EncoderMode::Frozen => {
            let z = b.frozen(|b| dp3_pointnet(b, "encoder", &pc, &cfg.encoder))?;
            b.stop_gradient(&z)?
        }
        EncoderMode::Finetune | EncoderMode::Scratch => dp3_pointnet(&mut b, "encoder", &pc, &cfg.encoder)?,
    };
    let widths = [Dim::new("s", cfg.state_hidden), Dim::new("s", cfg.state_hidden)];
    let s = b.mlp("state_mlp", &pos, &widths, Activation::Relu, false, LinearInit::Torch)?;
    let feat = |n: usize| vec![bd.clone(), steps.clone(), Dim::new("obs_feat", n)];
    let z = b.reshape(&z, feat(cfg.encoder.out))?;
    let s = b.reshape(&s, feat(cfg.state_hidden))?;
    let per_step = b.concat(&[&z, &s], "obs_feat")?;
    let cond_size = cfg.obs_steps * (cfg.encoder.out + cfg.state_hidden);
    let cond = b.reshape(&per_step, vec![bd.clone(), Dim::new("obs", cond_size)])?;

    let noise = b.random_normal(action.ty.dims.clone(), DType::F32)?;
    let t = b.random_int(vec![bd], 0, cfg.diffusion_steps as i64)?;
    let abar = squared_cosine_alphas_cumprod(cfg.diffusion_steps);
    let noisy = add_noise(&mut b, &action, &noise, &t, &abar)?;
    let pred = conditional_unet1d(&mut b, "unet", &noisy, &t, &cond, &cfg.unet)?;
    let loss = b.mse(&pred, &action)?;
    b.output("loss", &loss)?;
    b.finish()
}
