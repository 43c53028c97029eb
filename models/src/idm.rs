//! The inverse dynamics model g_psi: a GELU MLP 64 -> 256 -> 128 -> D_act on the feature difference
//! z_{t+k} - z_t (or on their concatenation, the paper's ablation).

use afro_dsl::{Activation, Dim, LinearInit, ModelBuilder, Result, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdmConfig {
    pub hidden: Vec<usize>,
    /// Latent action size D_act.
    pub d_act: usize,
}

impl Default for IdmConfig {
    fn default() -> Self {
        IdmConfig { hidden: vec![256, 128], d_act: 16 }
    }
}

/// Latent action `[..., act]` from `input [..., z]`.
pub fn idm(b: &mut ModelBuilder, name: &str, input: &Tensor, cfg: &IdmConfig) -> Result<Tensor> {
    let mut widths: Vec<Dim> = cfg.hidden.iter().map(|w| Dim::new("idm_hidden", *w)).collect();
    widths.push(Dim::new("act", cfg.d_act));
    b.mlp(name, input, &widths, Activation::Gelu, false, LinearInit::Torch)
}
