//! The DP3 point-cloud encoder (PointNet on xyz, no T-Net): per point Linear-LN-ReLU x3 (64, 128, 256),
//! max-pool over points, Linear(256, 64), LayerNorm(64). Parameter names follow DP3's module
//! (`mlp.0`, `mlp.1` = LayerNorm, `mlp.3`, ..., `final_projection.0`, `final_projection.1`).

use afro_dsl::{Dim, LinearInit, ModelBuilder, Result, SpecError, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointNetConfig {
    pub widths: Vec<usize>,
    pub out: usize,
    /// LayerNorm after every per-point linear (DP3's `use_layernorm`).
    pub layer_norm: bool,
    /// LayerNorm after the final projection (DP3's `final_norm = layernorm`).
    pub final_norm: bool,
}

impl Default for PointNetConfig {
    fn default() -> Self {
        PointNetConfig { widths: vec![64, 128, 256], out: 64, layer_norm: true, final_norm: true }
    }
}

/// Encodes points `[..., points, xyz]` into features `[..., z]`.
pub fn dp3_pointnet(b: &mut ModelBuilder, name: &str, points: &Tensor, cfg: &PointNetConfig) -> Result<Tensor> {
    let r = points.ty.rank();
    if r < 2 {
        return Err(SpecError::op(&b.path(), "dp3_pointnet", format!("needs [..., points, xyz], got {}", points.ty)));
    }
    let point_dim = points.ty.dims[r - 2].name.clone();
    b.scoped(name, |b| {
        let mut h = points.clone();
        b.scoped("mlp", |b| {
            let mut idx = 0;
            for w in &cfg.widths {
                h = b.linear(&idx.to_string(), &h, Dim::new("feat", *w), LinearInit::Torch, true)?;
                idx += 1;
                if cfg.layer_norm {
                    h = b.layer_norm(&idx.to_string(), &h, "feat", 1e-5, true)?;
                    idx += 1;
                }
                h = b.relu(&h)?;
                idx += 1;
            }
            Ok(())
        })?;
        let pooled = b.max(&h, &[&point_dim])?;
        b.scoped("final_projection", |b| {
            let z = b.linear("0", &pooled, Dim::new("z", cfg.out), LinearInit::Torch, true)?;
            if cfg.final_norm {
                b.layer_norm("1", &z, "z", 1e-5, true)
            } else {
                Ok(z)
            }
        })
    })
}
