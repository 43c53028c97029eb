//! The AFRO pretraining objective (paper Sec. 3; reference settings in shared/reference/afro-reference.md).
//!
//! For frame pairs (o_t, o_{t+k}): online features z = f_phi(o), teacher features zbar = f_xi(o) (frozen here,
//! EMA-updated by the pipeline), latent action alpha = g(z_{t+k} - z_t),
//! forward term  L_fwd = VICReg(h(noisy(zbar_{t+k}, tau), tau, z_t, alpha), zbar_{t+k}),
//! inverse consistency  L_bwd = VICReg(h(noisy(zbar_t, tau'), tau', z_{t+k}, g(z_t - z_{t+k})), zbar_t),
//! L = L_fwd + L_bwd, with tau, tau' ~ U{0..steps-1} drawn separately. Ablations are switches.

use crate::diffusion::{add_noise, squared_cosine_alphas_cumprod};
use crate::dit::{fdm, FdmConfig};
use crate::idm::{idm, IdmConfig};
use crate::pointnet::{dp3_pointnet, PointNetConfig};
use crate::vicreg::{vicreg, VicregConfig};
use afro_dsl::{DType, Dim, Graph, ModelBuilder, Result, SpecError, Tensor};
use serde::{Deserialize, Serialize};

/// What the IDM sees (paper ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdmInput {
    /// z_{t+k} - z_t (AFRO).
    Difference,
    /// [z_t, z_{t+k}].
    Concat,
}

/// The prediction loss (paper ablation: VICReg -> MSE).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionLoss {
    Vicreg,
    Mse,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AfroConfig {
    pub points: usize,
    pub encoder: PointNetConfig,
    pub idm: IdmConfig,
    pub fdm: FdmConfig,
    pub vicreg: VicregConfig,
    pub idm_input: IdmInput,
    pub inverse_consistency: bool,
    pub loss: PredictionLoss,
    pub diffusion_steps: usize,
}

impl Default for AfroConfig {
    fn default() -> Self {
        AfroConfig {
            points: 512,
            encoder: PointNetConfig::default(),
            idm: IdmConfig::default(),
            fdm: FdmConfig::default(),
            vicreg: VicregConfig::default(),
            idm_input: IdmInput::Difference,
            inverse_consistency: true,
            loss: PredictionLoss::Vicreg,
            diffusion_steps: 100,
        }
    }
}

/// Parameter prefixes: the online encoder, its frozen EMA teacher, the IDM and the FDM.
pub const ENCODER: &str = "encoder";
pub const TARGET_ENCODER: &str = "target_encoder";

struct Nets<'a> {
    cfg: &'a AfroConfig,
    abar: Vec<f64>,
    uses: usize,
}

impl Nets<'_> {
    /// Runs `f` defining parameters on first use and sharing them afterwards.
    fn shared<T>(
        &self,
        b: &mut ModelBuilder,
        first: bool,
        f: impl FnOnce(&mut ModelBuilder) -> Result<T>,
    ) -> Result<T> {
        if first {
            f(b)
        } else {
            b.reuse(f)
        }
    }

    fn latent_action(&mut self, b: &mut ModelBuilder, from: &Tensor, to: &Tensor) -> Result<Tensor> {
        let first = self.uses == 0;
        let input = match self.cfg.idm_input {
            IdmInput::Difference => b.sub(to, from)?,
            IdmInput::Concat => {
                let d = to.last_dim().size.known().unwrap_or(0);
                let mut dims = to.ty.dims.clone();
                let last = dims.len() - 1;
                dims[last] = Dim::new("z2", d);
                let to2 = b.reshape(to, dims.clone())?;
                let from2 = b.reshape(from, dims)?;
                b.concat(&[&from2, &to2], "z2")?
            }
        };
        let cfg = self.cfg.idm.clone();
        self.shared(b, first, |b| idm(b, "idm", &input, &cfg))
    }

    /// One prediction term: denoise the teacher target conditioned on `cond` and `alpha`; returns its loss.
    fn term(
        &mut self,
        b: &mut ModelBuilder,
        name: &str,
        target: &Tensor,
        cond: &Tensor,
        alpha: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let first = self.uses == 0;
        self.uses += 1;
        let batch = target.ty.dims[0].clone();
        let tau = b.scoped(name, |b| b.random_int(vec![batch.clone()], 0, self.cfg.diffusion_steps as i64))?;
        let noise = b.scoped(name, |b| b.random_normal(target.ty.dims.clone(), DType::F32))?;
        let noisy = b.scoped(name, |b| add_noise(b, target, &noise, &tau, &self.abar))?;
        let fcfg = self.cfg.fdm.clone();
        let pred = self.shared(b, first, |b| fdm(b, "fdm", &noisy, &tau, cond, alpha, &fcfg))?;
        let loss = match self.cfg.loss {
            PredictionLoss::Vicreg => vicreg(b, name, &pred, target, &self.cfg.vicreg)?.loss,
            PredictionLoss::Mse => b.scoped(name, |b| b.mse(&pred, target))?,
        };
        Ok((loss, pred))
    }
}

/// The AFRO loss over frame pairs `obs_t, obs_tk [batch, points, xyz]`. Outputs `loss`, `loss_fwd`,
/// (`loss_bwd`), and `feature_std` (mean per-dimension std of the online features, a collapse monitor).
pub fn afro_objective(cfg: &AfroConfig) -> Result<Graph> {
    if cfg.diffusion_steps == 0 {
        return Err(SpecError::Spec("afro: diffusion_steps must be at least 1".into()));
    }
    let mut b = ModelBuilder::new("afro");
    b.example_dim("B", 32);
    let dims = vec![Dim::sym("batch", "B"), Dim::new("points", cfg.points), Dim::new("xyz", 3)];
    let obs_t = b.input_f32("obs_t", dims.clone())?;
    let obs_tk = b.input_f32("obs_tk", dims)?;

    let z_t = dp3_pointnet(&mut b, ENCODER, &obs_t, &cfg.encoder)?;
    let z_tk = b.reuse(|b| dp3_pointnet(b, ENCODER, &obs_tk, &cfg.encoder))?;
    let zbar_t = b.frozen(|b| dp3_pointnet(b, TARGET_ENCODER, &obs_t, &cfg.encoder))?;
    let zbar_tk = b.frozen(|b| b.reuse(|b| dp3_pointnet(b, TARGET_ENCODER, &obs_tk, &cfg.encoder)))?;
    let (zbar_t, zbar_tk) = (b.stop_gradient(&zbar_t)?, b.stop_gradient(&zbar_tk)?);

    let mut nets = Nets { cfg, abar: squared_cosine_alphas_cumprod(cfg.diffusion_steps), uses: 0 };
    let alpha = nets.latent_action(&mut b, &z_t, &z_tk)?;
    let (l_fwd, _) = nets.term(&mut b, "forward", &zbar_tk, &z_t, &alpha)?;
    b.output("loss_fwd", &l_fwd)?;
    let loss = if cfg.inverse_consistency {
        let alpha_back = nets.latent_action(&mut b, &z_tk, &z_t)?;
        let (l_bwd, _) = nets.term(&mut b, "backward", &zbar_t, &z_tk, &alpha_back)?;
        b.output("loss_bwd", &l_bwd)?;
        b.add(&l_fwd, &l_bwd)?
    } else {
        l_fwd
    };
    let std = b.reduce(afro_dsl::ReduceKind::Var { ddof: 0 }, &z_t, &["batch"])?;
    let std = b.unary(afro_dsl::UnaryOp::Sqrt, &std)?;
    let std = b.mean_all(&std)?;
    let std = b.stop_gradient(&std)?;
    b.output("loss", &loss)?;
    b.output("feature_std", &std)?;
    b.finish()
}
