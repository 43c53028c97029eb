//! DP3's 'limits' normaliser: per channel, the dataset's [min, max] maps affinely onto [-1, 1].

use crate::dataset::{DataError, Demos, Result};
use afro_data::Shape;
use serde::{Deserialize, Serialize};

/// Channels whose range is below this are constant: they map to 0 instead of being blown up.
pub const RANGE_EPS: f32 = 1e-4;

/// Per-channel limits and the affine map `y = x * scale + offset` they give.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

impl Limits {
    /// The map for these limits, computed in f32 as the reference does.
    pub fn from_min_max(min: Vec<f32>, max: Vec<f32>) -> Result<Limits> {
        if min.len() != max.len() {
            return Err(DataError::Config(format!("limits: {} minima but {} maxima", min.len(), max.len())));
        }
        let (scale, offset) = min
            .iter()
            .zip(&max)
            .map(|(&lo, &hi)| {
                if hi - lo < RANGE_EPS {
                    (1.0, -lo)
                } else {
                    let s = 2.0 / (hi - lo);
                    (s, -1.0 - s * lo)
                }
            })
            .unzip();
        Ok(Limits { min, max, scale, offset })
    }

    /// Fits limits of `channels` channels over rows of flat slices (each a whole number of rows).
    pub fn fit<'a>(what: &'static str, channels: usize, parts: impl IntoIterator<Item = &'a [f32]>) -> Result<Limits> {
        let mut min = vec![f32::INFINITY; channels];
        let mut max = vec![f32::NEG_INFINITY; channels];
        let mut rows = 0;
        for part in parts {
            check_rows(what, part.len(), channels)?;
            for (i, &v) in part.iter().enumerate() {
                if !v.is_finite() {
                    return Err(DataError::NonFinite { what, index: rows * channels + i, value: v });
                }
                let c = i % channels;
                min[c] = min[c].min(v);
                max[c] = max[c].max(v);
            }
            rows += part.len() / channels.max(1);
        }
        if rows == 0 && channels > 0 {
            return Err(DataError::Config(format!("{what}: no values to fit limits on")));
        }
        Limits::from_min_max(min, max)
    }

    /// Scale 1, offset 0: leaves data as it is.
    pub fn identity(channels: usize) -> Limits {
        Limits {
            min: vec![-1.0; channels],
            max: vec![1.0; channels],
            scale: vec![1.0; channels],
            offset: vec![0.0; channels],
        }
    }

    pub fn channels(&self) -> usize {
        self.scale.len()
    }

    /// `x * scale + offset`, in place, on rows of [`channels`](Self::channels) values.
    pub fn normalize(&self, what: &'static str, data: &mut [f32]) -> Result<()> {
        check_rows(what, data.len(), self.channels())?;
        for row in data.chunks_exact_mut(self.channels().max(1)) {
            for ((x, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *x = *x * s + o;
            }
        }
        Ok(())
    }

    /// `(y - offset) / scale`, in place: the inverse of [`normalize`](Self::normalize).
    pub fn denormalize(&self, what: &'static str, data: &mut [f32]) -> Result<()> {
        check_rows(what, data.len(), self.channels())?;
        for row in data.chunks_exact_mut(self.channels().max(1)) {
            for ((x, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *x = (*x - o) / s;
            }
        }
        Ok(())
    }

    pub fn affine(&self) -> Affine {
        Affine { scale: self.scale.clone(), offset: self.offset.clone() }
    }

    fn check_channels(&self, what: &'static str, data: usize) -> Result<()> {
        if self.channels() == data {
            Ok(())
        } else {
            Err(DataError::Channels { what, normalizer: self.channels(), data })
        }
    }
}

fn check_rows(what: &'static str, len: usize, channels: usize) -> Result<()> {
    if (channels == 0 && len == 0) || (channels > 0 && len.is_multiple_of(channels)) {
        Ok(())
    } else {
        Err(DataError::Length { what, len, channels })
    }
}

/// `y = x * scale + offset` per channel, for code that applies the map elsewhere (the evaluator, on device).
#[derive(Debug, Clone, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

/// The maps of all three fields; the point cloud's is the identity when it is not normalised.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalizerArrays {
    pub point_cloud: Affine,
    pub agent_pos: Affine,
    pub action: Affine,
}

/// The normaliser of a dataset; saved with checkpoints as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// x, y, z over all points of all frames; `None` when point clouds are left as they are.
    pub point_cloud: Option<Limits>,
    pub agent_pos: Limits,
    pub action: Limits,
}

impl Normalizer {
    /// Limits of every field over all frames of all episodes.
    pub fn fit(demos: &Demos, normalize_points: bool) -> Result<Normalizer> {
        let eps = &demos.episodes;
        let point_cloud = if normalize_points {
            Some(Limits::fit("point_cloud", 3, eps.iter().map(|e| e.point_cloud.as_slice()))?)
        } else {
            None
        };
        let n = Normalizer {
            point_cloud,
            agent_pos: Limits::fit("agent_pos", demos.shape.agent_pos_dim, eps.iter().map(|e| e.agent_pos.as_slice()))?,
            action: Limits::fit("action", demos.shape.action_dim, eps.iter().map(|e| e.action.as_slice()))?,
        };
        Ok(n)
    }

    /// Leaves every field as it is (points not normalised).
    pub fn identity(shape: Shape) -> Normalizer {
        Normalizer {
            point_cloud: None,
            agent_pos: Limits::identity(shape.agent_pos_dim),
            action: Limits::identity(shape.action_dim),
        }
    }

    /// An error unless the channels match `shape` (a normaliser loaded from a checkpoint of other data).
    pub fn check(&self, shape: Shape) -> Result<()> {
        if let Some(pc) = &self.point_cloud {
            pc.check_channels("point_cloud", 3)?;
        }
        self.agent_pos.check_channels("agent_pos", shape.agent_pos_dim)?;
        self.action.check_channels("action", shape.action_dim)
    }

    /// Points as flat x, y, z triples; a no-op when points are not normalised.
    pub fn normalize_points(&self, xyz: &mut [f32]) -> Result<()> {
        match &self.point_cloud {
            Some(l) => l.normalize("point_cloud", xyz),
            None => check_rows("point_cloud", xyz.len(), 3),
        }
    }

    pub fn normalize_agent_pos(&self, data: &mut [f32]) -> Result<()> {
        self.agent_pos.normalize("agent_pos", data)
    }

    pub fn normalize_action(&self, data: &mut [f32]) -> Result<()> {
        self.action.normalize("action", data)
    }

    /// Policy outputs back to the environment's action units.
    pub fn denormalize_action(&self, data: &mut [f32]) -> Result<()> {
        self.action.denormalize("action", data)
    }

    pub fn as_arrays(&self) -> NormalizerArrays {
        let point_cloud = self.point_cloud.as_ref().map_or_else(|| Limits::identity(3).affine(), Limits::affine);
        NormalizerArrays { point_cloud, agent_pos: self.agent_pos.affine(), action: self.action.affine() }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("plain numbers and vectors serialise")
    }

    pub fn from_json(text: &str) -> Result<Normalizer> {
        let n: Normalizer = serde_json::from_str(text)?;
        let bad = |what: &str, l: &Limits| {
            let [a, b, c, d] = [l.min.len(), l.max.len(), l.scale.len(), l.offset.len()];
            (a != b || a != c || a != d).then(|| {
                DataError::Config(format!(
                    "normaliser JSON: {what} has {a} minima, {b} maxima, {c} scales and {d} offsets"
                ))
            })
        };
        let fields =
            [("point_cloud", n.point_cloud.as_ref()), ("agent_pos", Some(&n.agent_pos)), ("action", Some(&n.action))];
        if let Some(e) = fields.iter().find_map(|(w, l)| l.and_then(|l| bad(w, l))) {
            return Err(e);
        }
        Ok(n)
    }
}
