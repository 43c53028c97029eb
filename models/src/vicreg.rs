//! VICReg (Bardes et al. 2022) between a prediction and a target feature, and the MSE ablation.
//!
//! inv = mean((pred - target)^2); var = mean(relu(gamma - sqrt(Var_batch + eps))); cov = sum of squared
//! off-diagonal covariance entries (covariance over N - 1) / D; loss = l_inv inv + l_var var + l_cov cov. As in
//! VICReg's reference implementation the variance term is the mean of the two branches' and the covariance
//! term their sum (the target's parts are constants when it carries no gradient); `ddof` picks the biased
//! (0, AFRO's reference code) or unbiased (1) variance inside the hinge.

use afro_dsl::{DType, Dim, ModelBuilder, Result, SpecError, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VicregConfig {
    pub inv_weight: f64,
    pub var_weight: f64,
    pub cov_weight: f64,
    pub gamma: f64,
    pub eps: f64,
    pub ddof: u32,
}

impl Default for VicregConfig {
    fn default() -> Self {
        VicregConfig { inv_weight: 25.0, var_weight: 25.0, cov_weight: 1.0, gamma: 1.0, eps: 1e-4, ddof: 0 }
    }
}

/// The three terms and the weighted loss, all scalars.
pub struct VicregTerms {
    pub loss: Tensor,
    pub inv: Tensor,
    pub var: Tensor,
    pub cov: Tensor,
}

/// mean over features of relu(gamma - sqrt(Var_samples + eps)).
pub fn var_term(b: &mut ModelBuilder, x: &Tensor, samples: &[&str], cfg: &VicregConfig) -> Result<Tensor> {
    let v = b.reduce(afro_dsl::ReduceKind::Var { ddof: cfg.ddof }, x, samples)?;
    let v = b.shift(&v, cfg.eps)?;
    let std = b.unary(afro_dsl::UnaryOp::Sqrt, &v)?;
    let neg = b.scale(&std, -1.0)?;
    let gap = b.shift(&neg, cfg.gamma)?;
    let r = b.relu(&gap)?;
    b.mean_all(&r)
}

/// Sum of squared off-diagonal entries of the feature covariance over the sample dimensions `samples`
/// (covariance over N - 1, N their total size), divided by the feature size D.
pub fn covariance_penalty(b: &mut ModelBuilder, x: &Tensor, samples: &[&str]) -> Result<Tensor> {
    let feat = x.last_dim();
    let d = feat.size.known().ok_or_else(|| SpecError::op(&b.path(), "vicreg", "feature size must be known"))?;
    let mean = b.mean(x, samples)?;
    let xc = b.sub(x, &mean)?;
    let mut renamed = xc.ty.dims.clone();
    let last = renamed.len() - 1;
    renamed[last] = Dim::new("feat_b", d);
    let xc2 = b.reshape(&xc, renamed)?;
    let outer = b.einsum(&xc, &xc2, &[&feat.name, "feat_b"])?;
    let mut n = b.scalar(1.0, x.ty.dtype);
    for s in samples {
        let size = b.dim_size(x, s, x.ty.dtype)?;
        n = b.mul(&n, &size)?;
    }
    let denom = b.shift(&n, -1.0)?; // VICReg's covariance divides by N - 1
    let cov = b.div(&outer, &denom)?;
    let mask: Vec<f64> = (0..d * d).map(|i| if i / d == i % d { 0.0 } else { 1.0 }).collect();
    let mask = b.constant(mask, vec![feat.clone(), Dim::new("feat_b", d)], DType::F32)?;
    let off = b.mul(&cov, &mask)?;
    let sq = b.square(&off)?;
    let total = b.sum(&sq, &[&feat.name, "feat_b"])?;
    b.scale(&total, 1.0 / d as f64)
}

/// VICReg of `pred` against `target`, both `[samples.., z]`: every dimension but the last is a sample
/// dimension (one batch, or windows x pairs), over which variances and covariances are taken.
pub fn vicreg(
    b: &mut ModelBuilder,
    name: &str,
    pred: &Tensor,
    target: &Tensor,
    cfg: &VicregConfig,
) -> Result<VicregTerms> {
    if pred.ty.rank() < 2 || pred.ty != target.ty {
        return Err(SpecError::op(
            &b.path(),
            "vicreg",
            format!("needs pred and target of one type [samples.., z], got {} and {}", pred.ty, target.ty),
        ));
    }
    let owned: Vec<String> = pred.ty.dims[..pred.ty.rank() - 1].iter().map(|d| d.name.clone()).collect();
    let samples: Vec<&str> = owned.iter().map(String::as_str).collect();
    b.scoped(name, |b| {
        let inv = b.mse(pred, target)?;
        let (vp, vt) = (var_term(b, pred, &samples, cfg)?, var_term(b, target, &samples, cfg)?);
        let vs = b.add(&vp, &vt)?;
        let var = b.scale(&vs, 0.5)?;
        let (cp, ct) = (covariance_penalty(b, pred, &samples)?, covariance_penalty(b, target, &samples)?);
        let cov = b.add(&cp, &ct)?;
        let wi = b.scale(&inv, cfg.inv_weight)?;
        let wv = b.scale(&var, cfg.var_weight)?;
        let wc = b.scale(&cov, cfg.cov_weight)?;
        let s = b.add(&wi, &wv)?;
        let loss = b.add(&s, &wc)?;
        Ok(VicregTerms { loss, inv, var, cov })
    })
}
