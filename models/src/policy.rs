//! The DP3-style diffusion policy objective on a (frozen, fine-tuned or from-scratch) point-cloud encoder.
//!
//! Observation: per observed step, the 64-d point-cloud feature and a state MLP Linear(d, 64)-ReLU-Linear(64, 64)
//! (128 per step, 2 steps -> global condition 256). The U-Net denoises the 16-step action sequence, trained
//! with the 'sample' objective: MSE(unet(add_noise(a, eps, t), t, cond), a) with t ~ U{0..steps-1}.
//! [`policy_sampler`] is the acting graph: the same parameters, DDIM (or DDPM) from noise to an action sequence.

use crate::diffusion::{add_noise, sample, squared_cosine_alphas_cumprod, Prediction, SamplerConfig};
use crate::encoder::{encode, EncoderConfig};
use crate::unet::{conditional_unet1d, UnetConfig};
use afro_dsl::{Activation, DType, Dim, Graph, LinearInit, ModelBuilder, Result, SpecError, Tensor};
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
    pub encoder: EncoderConfig,
    pub encoder_mode: EncoderMode,
    pub state_hidden: usize,
    pub unet: UnetConfig,
    /// Training uses its `train_steps`, `prediction` and schedule; acting runs it.
    pub sampler: SamplerConfig,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            points: 512,
            state_dim: 9,
            action_dim: 4,
            horizon: 16,
            obs_steps: 2,
            encoder: EncoderConfig::default(),
            encoder_mode: EncoderMode::Frozen,
            state_hidden: 64,
            unet: UnetConfig::default(),
            sampler: SamplerConfig::default(),
        }
    }
}

struct ObsInputs {
    batch: Dim,
    point_cloud: Tensor,
    agent_pos: Tensor,
}

fn check(cfg: &PolicyConfig) -> Result<()> {
    if !cfg.horizon.is_multiple_of(1 << (cfg.unet.down_dims.len().saturating_sub(1))) {
        return Err(SpecError::Spec(format!(
            "policy: horizon {} must be divisible by 2^(levels-1) for the U-Net's down/up sampling",
            cfg.horizon
        )));
    }
    Ok(())
}

fn observation_inputs(b: &mut ModelBuilder, cfg: &PolicyConfig) -> Result<ObsInputs> {
    let batch = Dim::sym("batch", "B");
    let steps = Dim::new("obs_steps", cfg.obs_steps);
    let point_cloud = b.input_f32(
        "point_cloud",
        vec![batch.clone(), steps.clone(), Dim::new("points", cfg.points), Dim::new("xyz", 3)],
    )?;
    let agent_pos = b.input_f32("agent_pos", vec![batch.clone(), steps, Dim::new("state", cfg.state_dim)])?;
    Ok(ObsInputs { batch, point_cloud, agent_pos })
}

/// The global condition `[batch, obs]`: per observed step [encoder feature, state MLP], flattened.
fn observation_condition(b: &mut ModelBuilder, cfg: &PolicyConfig, obs: &ObsInputs, frozen: bool) -> Result<Tensor> {
    let z = if frozen {
        let z = b.frozen(|b| encode(b, "encoder", &obs.point_cloud, &cfg.encoder))?;
        b.stop_gradient(&z)?
    } else {
        encode(b, "encoder", &obs.point_cloud, &cfg.encoder)?
    };
    let widths = [Dim::new("s", cfg.state_hidden), Dim::new("s", cfg.state_hidden)];
    let s = b.mlp("state_mlp", &obs.agent_pos, &widths, Activation::Relu, false, LinearInit::Torch)?;
    let steps = Dim::new("obs_steps", cfg.obs_steps);
    let feat = |n: usize| vec![obs.batch.clone(), steps.clone(), Dim::new("obs_feat", n)];
    let z = b.reshape(&z, feat(cfg.encoder.out()))?;
    let s = b.reshape(&s, feat(cfg.state_hidden))?;
    let per_step = b.concat(&[&z, &s], "obs_feat")?;
    let cond_size = cfg.obs_steps * (cfg.encoder.out() + cfg.state_hidden);
    b.reshape(&per_step, vec![obs.batch.clone(), Dim::new("obs", cond_size)])
}

/// Inputs `point_cloud [batch, obs_steps, points, xyz]`, `agent_pos [batch, obs_steps, state]`,
/// `action [batch, horizon, act]`; outputs `loss`.
pub fn policy_objective(cfg: &PolicyConfig) -> Result<Graph> {
    check(cfg)?;
    let mut b = ModelBuilder::new("dp3_policy");
    b.example_dim("B", 128);
    let obs = observation_inputs(&mut b, cfg)?;
    let bd = obs.batch.clone();
    let action =
        b.input_f32("action", vec![bd.clone(), Dim::new("horizon", cfg.horizon), Dim::new("act", cfg.action_dim)])?;
    let cond = observation_condition(&mut b, cfg, &obs, cfg.encoder_mode == EncoderMode::Frozen)?;

    let steps = cfg.sampler.train_steps;
    let noise = b.random_normal(action.ty.dims.clone(), DType::F32)?;
    let t = b.random_int(vec![bd], 0, steps as i64)?;
    let abar = squared_cosine_alphas_cumprod(steps);
    let noisy = add_noise(&mut b, &action, &noise, &t, &abar)?;
    let pred = conditional_unet1d(&mut b, "unet", &noisy, &t, &cond, &cfg.unet)?;
    let target = match cfg.sampler.prediction {
        Prediction::Sample => action,
        Prediction::Epsilon => noise,
    };
    let loss = b.mse(&pred, &target)?;
    b.output("loss", &loss)?;
    b.finish()
}

/// The acting graph: from the observations and the call's rng, `action [batch, horizon, act]` (normalised
/// units) by running the sampler from Gaussian noise. Parameter names equal [`policy_objective`]'s.
pub fn policy_sampler(cfg: &PolicyConfig) -> Result<Graph> {
    check(cfg)?;
    let mut b = ModelBuilder::new("dp3_policy_act");
    b.example_dim("B", 50);
    let obs = observation_inputs(&mut b, cfg)?;
    let cond = observation_condition(&mut b, cfg, &obs, false)?;
    let dims = vec![obs.batch.clone(), Dim::new("horizon", cfg.horizon), Dim::new("act", cfg.action_dim)];
    let x = b.scoped("init_noise", |b| b.random_normal(dims, DType::F32))?;
    let abar = squared_cosine_alphas_cumprod(cfg.sampler.train_steps);
    let unet = cfg.unet.clone();
    let mut denoise = |b: &mut ModelBuilder, x: &Tensor, t: &Tensor, first: bool| {
        if first {
            conditional_unet1d(b, "unet", x, t, &cond, &unet)
        } else {
            b.reuse(|b| conditional_unet1d(b, "unet", x, t, &cond, &unet))
        }
    };
    let action = sample(&mut b, &x, &abar, &cfg.sampler, &mut denoise)?;
    b.output("action", &action)?;
    b.finish()
}
