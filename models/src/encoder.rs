//! The point-cloud encoder choice shared by the objectives: DP3's PointNet (simulation) or a Point Transformer
//! (the paper's real-world backbone). Both map `[..., points, xyz]` to `[..., z]`.

use crate::point_transformer::{point_transformer, PointTransformerConfig};
use crate::pointnet::{dp3_pointnet, PointNetConfig};
use afro_dsl::{ModelBuilder, Result, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    Pointnet,
    PointTransformer,
}

/// `kind` picks the network; the other section is ignored, so a config can keep both.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    pub kind: EncoderKind,
    pub pointnet: PointNetConfig,
    pub point_transformer: PointTransformerConfig,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            kind: EncoderKind::Pointnet,
            pointnet: PointNetConfig::default(),
            point_transformer: PointTransformerConfig::default(),
        }
    }
}

impl EncoderConfig {
    pub fn point_transformer() -> Self {
        EncoderConfig { kind: EncoderKind::PointTransformer, ..Self::default() }
    }

    /// Feature size.
    pub fn out(&self) -> usize {
        match self.kind {
            EncoderKind::Pointnet => self.pointnet.out,
            EncoderKind::PointTransformer => self.point_transformer.out,
        }
    }
}

pub fn encode(b: &mut ModelBuilder, name: &str, points: &Tensor, cfg: &EncoderConfig) -> Result<Tensor> {
    match cfg.kind {
        EncoderKind::Pointnet => dp3_pointnet(b, name, points, &cfg.pointnet),
        EncoderKind::PointTransformer => point_transformer(b, name, points, &cfg.point_transformer),
    }
}
