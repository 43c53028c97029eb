//! Diffusion noise schedules and the forward (noising) process.

use afro_dsl::{DType, Dim, ModelBuilder, Result, SpecError, Tensor};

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
    if t.ty.rank() != 1 || x0.ty.rank() < 1 || x0.ty.dims[0] != t.ty.dims[0] {
        return Err(SpecError::op(
            &b.path(),
            "add_noise",
            format!("needs x0 [batch, ...] and t [batch], got {} and {}", x0.ty, t.ty),
        ));
    }
    let n = alphas_cumprod.len();
    let step = Dim::new("diffusion_step", n);
    let sqrt_ab: Vec<f64> = alphas_cumprod.iter().map(|a| a.sqrt()).collect();
    let sqrt_1m: Vec<f64> = alphas_cumprod.iter().map(|a| (1.0 - a).sqrt()).collect();
    let ta = b.constant(sqrt_ab, vec![step.clone()], DType::F32)?;
    let tb = b.constant(sqrt_1m, vec![step.clone()], DType::F32)?;
    let (a, s) = (b.gather(&ta, t, "diffusion_step")?, b.gather(&tb, t, "diffusion_step")?);
    // [batch] -> [batch, 1, ...] so the coefficients broadcast over the sample.
    let mut dims = vec![t.ty.dims[0].clone()];
    dims.extend((1..x0.ty.rank()).map(|i| Dim::new(format!("one{i}"), 1)));
    let (a, s) = (b.reshape(&a, dims.clone())?, b.reshape(&s, dims)?);
    let xa = b.mul(x0, &a)?;
    let ns = b.mul(noise, &s)?;
    b.add(&xa, &ns)
}
