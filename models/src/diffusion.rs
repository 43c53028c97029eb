//! Diffusion noise schedules and the forward (noising) process.

use afro_dsl::{DType, Dim, ModelBuilder, Result, SpecError, Tensor};
use serde::{Deserialize, Serialize};

/// alpha-bar of the squared-cosine schedule (Nichol & Dhariwal 2021; diffusers' `squaredcos_cap_v2`):
/// betas_i = min(1 - f((i+1)/T) / f(i/T), 0.999) with f(t) = cos((t + 0.008) / 1.008 * pi/2)^2,
/// alpha-bar_i = prod_{j <= i} (1 - beta_j).
pub fn squared_cosine_alphas_cumprod(steps: usize) -> Vec<f64> {
    let f = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
    let mut out = Vec::with_capacity(steps);
    let mut prod = 1.0;
    for i in 0..steps {
        let beta = (1.0 - f((i + 1) as f64 / steps as f64) / f(i as f64 / steps as f64)).min(0.999);
        prod *= 1.0 - beta;
        out.push(prod);
    }
    out
}

/// x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise for `x0, noise [batch, ...]` and steps `t [batch]` (i32).
pub fn add_noise(
    b: &mut ModelBuilder,
    x0: &Tensor,
    noise: &Tensor,
    t: &Tensor,
    alphas_cumprod: &[f64],
) -> Result<Tensor> {
    let r = t.ty.rank();
    if r == 0 || x0.ty.rank() < r || x0.ty.dims[..r] != t.ty.dims[..] {
        return Err(SpecError::op(
            &b.path(),
            "add_noise",
            format!("needs x0 [samples.., ...] and t [samples..], got {} and {}", x0.ty, t.ty),
        ));
    }
    let n = alphas_cumprod.len();
    let step = Dim::new("diffusion_step", n);
    let sqrt_ab: Vec<f64> = alphas_cumprod.iter().map(|a| a.sqrt()).collect();
    let sqrt_1m: Vec<f64> = alphas_cumprod.iter().map(|a| (1.0 - a).sqrt()).collect();
    let ta = b.constant(sqrt_ab, vec![step.clone()], DType::F32)?;
    let tb = b.constant(sqrt_1m, vec![step.clone()], DType::F32)?;
    let (a, s) = (b.gather(&ta, t, "diffusion_step")?, b.gather(&tb, t, "diffusion_step")?);
    // [samples..] -> [samples.., 1, ...] so the coefficients broadcast over the sample.
    let mut dims = t.ty.dims.clone();
    dims.extend((r..x0.ty.rank()).map(|i| Dim::new(format!("one{i}"), 1)));
    let (a, s) = (b.reshape(&a, dims.clone())?, b.reshape(&s, dims)?);
    let xa = b.mul(x0, &a)?;
    let ns = b.mul(noise, &s)?;
    b.add(&xa, &ns)
}

/// What the denoiser predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The clean sample x0 (AFRO/DP3 policies).
    Sample,
    /// The added noise.
    Epsilon,
}

/// Which reverse process turns noise into a sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SamplerKind {
    /// DDIM (Song et al. 2021) with eta = 0: deterministic given the starting noise (DP3's choice).
    Ddim,
    /// DDPM ancestral sampling (Ho et al. 2020) with the "fixed small" posterior variance.
    Ddpm,
}

/// DDIM's direction term: what multiplies sqrt(1 - alpha-bar_prev).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DdimUpdate {
    /// The noise implied by x_t and the (clipped) predicted x0 (Song et al.; diffusers after its issue 1486).
    #[default]
    Textbook,
    /// The raw model output, whatever it predicts (diffusers 0.11.1, which DP3 and AFRO pin: for 'sample'
    /// prediction the direction term is the unclipped predicted x0; the published numbers come from it).
    #[serde(rename = "diffusers_0_11")]
    Diffusers011,
}

impl DdimUpdate {
    pub const ALL: [DdimUpdate; 2] = [DdimUpdate::Textbook, DdimUpdate::Diffusers011];

    /// The config's spelling (`policy.model.sampler.ddim_update`).
    pub fn name(self) -> &'static str {
        match self {
            DdimUpdate::Textbook => "textbook",
            DdimUpdate::Diffusers011 => "diffusers_0_11",
        }
    }
}

/// A diffusion sampler with diffusers' defaults as DP3 configures them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    pub kind: SamplerKind,
    pub train_steps: usize,
    pub inference_steps: usize,
    pub clip_sample: bool,
    pub prediction: Prediction,
    /// DDIM: the last step goes to alpha-bar = 1 (diffusers' `set_alpha_to_one`); DDPM always does.
    pub set_alpha_to_one: bool,
    /// DDIM: the textbook update or diffusers 0.11.1's.
    pub ddim_update: DdimUpdate,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            kind: SamplerKind::Ddim,
            train_steps: 100,
            inference_steps: 10,
            clip_sample: true,
            prediction: Prediction::Sample,
            set_alpha_to_one: true,
            ddim_update: DdimUpdate::Textbook,
        }
    }
}

impl SamplerConfig {
    pub fn ddpm() -> Self {
        SamplerConfig { kind: SamplerKind::Ddpm, ..Self::default() }
    }

    /// "leading" spacing: t = (inference_steps - 1 - i) * (train_steps / inference_steps).
    pub fn timesteps(&self) -> Vec<usize> {
        let ratio = self.train_steps / self.inference_steps.max(1);
        (0..self.inference_steps).rev().map(|i| i * ratio).collect()
    }

    fn check(&self, abar: &[f64]) -> Result<()> {
        if self.inference_steps == 0 || self.inference_steps > self.train_steps || abar.len() != self.train_steps {
            return Err(SpecError::Spec(format!(
                "sampler: need 1 <= inference_steps ({}) <= train_steps ({}) = schedule length ({})",
                self.inference_steps,
                self.train_steps,
                abar.len()
            )));
        }
        Ok(())
    }
}

/// The denoiser called at every step: `(builder, x_t, t [batch] i32, first call) -> prediction`.
pub type Denoiser<'a> = dyn FnMut(&mut ModelBuilder, &Tensor, &Tensor, bool) -> Result<Tensor> + 'a;

/// Runs the reverse process from `x_t` (pure noise at the first timestep) through `cfg.inference_steps`
/// denoiser calls. The timesteps are constants, so the whole sampler is one graph that jit compiles once;
/// DDPM draws its per-step noise from the call's rng.
pub fn sample(
    b: &mut ModelBuilder,
    x_t: &Tensor,
    abar: &[f64],
    cfg: &SamplerConfig,
    denoise: &mut Denoiser<'_>,
) -> Result<Tensor> {
    cfg.check(abar)?;
    let ratio = cfg.train_steps / cfg.inference_steps;
    let batch = x_t.ty.dims[0].clone();
    let mut x = x_t.clone();
    for (i, t) in cfg.timesteps().into_iter().enumerate() {
        let ts = b.scalar(t as f64, DType::I32);
        let ts = b.broadcast_to(&ts, vec![batch.clone()])?;
        let out = denoise(b, &x, &ts, i == 0)?;
        let a_t = abar[t];
        let a_prev = if t >= ratio {
            abar[t - ratio]
        } else if cfg.set_alpha_to_one || cfg.kind == SamplerKind::Ddpm {
            1.0
        } else {
            abar[0]
        };
        let x0 = predicted_sample(b, &x, &out, a_t, cfg)?;
        x = match cfg.kind {
            SamplerKind::Ddim => {
                // eps implied by (x_t, x0) (or diffusers 0.11.1's raw output), then step to t_prev with eta = 0.
                let eps = match cfg.ddim_update {
                    DdimUpdate::Textbook => {
                        let s = b.scale(&x0, -a_t.sqrt())?;
                        let num = b.add(&x, &s)?;
                        b.scale(&num, 1.0 / (1.0 - a_t).sqrt())?
                    }
                    DdimUpdate::Diffusers011 => out.clone(),
                };
                let xa = b.scale(&x0, a_prev.sqrt())?;
                let ea = b.scale(&eps, (1.0 - a_prev).sqrt())?;
                b.add(&xa, &ea)?
            }
            SamplerKind::Ddpm => {
                // Posterior q(x_prev | x_t, x0) of the strided chain: alpha_t = abar_t / abar_prev.
                let alpha = a_t / a_prev;
                let beta = 1.0 - alpha;
                let c0 = a_prev.sqrt() * beta / (1.0 - a_t);
                let ct = alpha.sqrt() * (1.0 - a_prev) / (1.0 - a_t);
                let m0 = b.scale(&x0, c0)?;
                let mt = b.scale(&x, ct)?;
                let mean = b.add(&m0, &mt)?;
                if t > 0 {
                    let var = ((1.0 - a_prev) / (1.0 - a_t) * beta).max(1e-20);
                    let z = b.scoped(&format!("ddpm_noise_{i}"), |b| b.random_normal(x.ty.dims.clone(), x.ty.dtype))?;
                    let z = b.scale(&z, var.sqrt())?;
                    b.add(&mean, &z)?
                } else {
                    mean
                }
            }
        };
    }
    Ok(x)
}

/// x0 from the denoiser's output, clipped to [-1, 1] when the config asks (data are normalised to it).
fn predicted_sample(b: &mut ModelBuilder, x: &Tensor, out: &Tensor, a_t: f64, cfg: &SamplerConfig) -> Result<Tensor> {
    let mut x0 = match cfg.prediction {
        Prediction::Sample => out.clone(),
        Prediction::Epsilon => {
            let s = b.scale(out, -(1.0 - a_t).sqrt())?;
            let num = b.add(x, &s)?;
            b.scale(&num, 1.0 / a_t.sqrt())?
        }
    };
    if cfg.clip_sample {
        let lo = b.scalar(-1.0, x0.ty.dtype);
        let hi = b.scalar(1.0, x0.ty.dtype);
        x0 = b.binary(afro_dsl::BinaryOp::Maximum, &x0, &lo)?;
        x0 = b.binary(afro_dsl::BinaryOp::Minimum, &x0, &hi)?;
    }
    Ok(x0)
}
