//! [`DatasetWriter`]: episodes in, one finished MCAP file out (or none at all).

use crate::error::{describe, DataError, Result};
use crate::schema::{self, Flag, Scalar, Vector, ENCODING};
use crate::{
    DatasetInfo, EpisodeInfo, Shape, Step, CAMERA_PREFIX, DATASET_METADATA, EPISODE_KEY, EPISODE_METADATA, FORMAT,
    FORMAT_VERSION, RESERVED_DATASET_KEYS, RESERVED_EPISODE_KEYS, TOPICS,
};
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

type McapWriter = mcap::Writer<BufWriter<File>>;

struct OpenEpisode {
    info: EpisodeInfo,
    /// Channel ids, in the order of [`TOPICS`].
    channels: [u16; 5],
    steps: u32,
    any_success: bool,
}

/// Writes one episode set to `<path>.tmp` and renames it onto `path` in [`finish`](Self::finish).
///
/// A writer dropped before `finish` (an error, a panic) removes its temporary file; a process killed mid-write
/// leaves only `<path>.tmp`. Either way nothing incomplete ever carries the final name.
pub struct DatasetWriter {
    path: PathBuf,
    tmp: PathBuf,
    mcap: Option<McapWriter>,
    info: DatasetInfo,
    dt_ns: u64,
    /// Schema ids: point cloud, vector, scalar, flag.
    schemas: [u16; 4],
    shape: Option<Shape>,
    episodes: usize,
    total_steps: u64,
    current: Option<OpenEpisode>,
    buf: Vec<u8>,
}

/// `<path>.tmp`: the file a writer works on until it is finished.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

impl DatasetWriter {
    /// Starts a dataset file at `path` (written to `<path>.tmp` until [`finish`](Self::finish)).
    pub fn create(path: impl AsRef<Path>, info: DatasetInfo) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let invalid = |detail: String| DataError::Invalid { path: path.clone(), detail };
        if !(info.dt.is_finite() && info.dt > 0.0) {
            return Err(invalid(format!("dt must be a positive number of seconds, got {}", info.dt)));
        }
        let dt_ns = (info.dt * 1e9).round();
        if !(1.0..=u64::MAX as f64).contains(&dt_ns) {
            return Err(invalid(format!("dt {} s is not a whole number of nanoseconds >= 1", info.dt)));
        }
        for key in info.extra.keys() {
            if RESERVED_DATASET_KEYS.contains(&key.as_str()) || key.starts_with(CAMERA_PREFIX) {
                return Err(invalid(format!(
                    "metadata key `{key}` is reserved by the format (put camera parameters in `camera`)"
                )));
            }
        }
        if path.file_name().is_none() {
            return Err(invalid("not a file path".to_string()));
        }
        let tmp = tmp_path(&path);
        let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, "create", e))?;
        let options = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .library(format!("afro-data {}", env!("CARGO_PKG_VERSION")));
        let mut mcap = options.create(BufWriter::new(file)).map_err(|e| write_error(&tmp, "header", &e))?;
        let pc = schema::point_cloud_descriptor_set();
        let afro = schema::afro_descriptor_set();
        let mut schemas = [0u16; 4];
        for (slot, (name, data)) in schemas.iter_mut().zip([
            (schema::POINT_CLOUD_SCHEMA, &pc),
            (schema::VECTOR_SCHEMA, &afro),
            (schema::SCALAR_SCHEMA, &afro),
            (schema::FLAG_SCHEMA, &afro),
        ]) {
            *slot = mcap.add_schema(name, ENCODING, data).map_err(|e| write_error(&tmp, "schema", &e))?;
        }
        Ok(DatasetWriter {
            path,
            tmp,
            mcap: Some(mcap),
            info,
            dt_ns: dt_ns as u64,
            schemas,
            shape: None,
            episodes: 0,
            total_steps: 0,
            current: None,
            buf: Vec::new(),
        })
    }

    /// The final path (where the file appears after [`finish`](Self::finish)).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Number of episodes ended so far.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    fn invalid(&self, detail: String) -> DataError {
        DataError::Invalid { path: self.path.clone(), detail }
    }

    fn mcap(&mut self) -> &mut McapWriter {
        self.mcap.as_mut().expect("the mcap writer lives until finish")
    }

    /// Opens episode number [`episodes()`](Self::episodes): its five channels, tagged `{"episode": "<index>"}`.
    pub fn begin_episode(&mut self, info: EpisodeInfo) -> Result<()> {
        if self.current.is_some() {
            return Err(
                self.invalid(format!("begin_episode: episode {} is still open (end_episode first)", self.episodes))
            );
        }
        if let Some(k) = info.extra.keys().find(|k| RESERVED_EPISODE_KEYS.contains(&k.as_str())) {
            return Err(self.invalid(format!("episode metadata key `{k}` is reserved by the format")));
        }
        let index = self.episodes;
        let metadata = BTreeMap::from([(EPISODE_KEY.to_string(), index.to_string())]);
        let schema_ids = [self.schemas[0], self.schemas[1], self.schemas[1], self.schemas[2], self.schemas[3]];
        let mut channels = [0u16; 5];
        for (i, topic) in TOPICS.iter().enumerate() {
            let r = self.mcap().add_channel(schema_ids[i], topic, ENCODING, &metadata);
            channels[i] = match r {
                Ok(id) => id,
                Err(mcap::McapError::TooManyChannels) => {
                    return Err(self.invalid(format!(
                        "episode {index}: an MCAP file holds at most 65535 channels, {} episodes of 5 topics",
                        u16::MAX / 5
                    )))
                }
                Err(e) => return Err(write_error(&self.tmp, "channel", &e)),
            };
        }
        self.current = Some(OpenEpisode { info, channels, steps: 0, any_success: false });
        Ok(())
    }

    /// Appends a step to the open episode. Every step of the file must have the shapes of the first one.
    pub fn write_step(&mut self, step: &Step<'_>) -> Result<()> {
        let index = self.episodes;
        let Some(ep) = &self.current else {
            return Err(self.invalid("write_step: no episode is open (begin_episode first)".to_string()));
        };
        let t = ep.steps;
        let channels = ep.channels;
        let shape = Shape {
            points: step.point_cloud.len(),
            agent_pos_dim: step.agent_pos.len(),
            action_dim: step.action.len(),
        };
        match self.shape {
            None => self.shape = Some(shape),
            Some(s) if s == shape => {}
            Some(s) => {
                let mut diffs = Vec::new();
                for (what, unit, got, want) in [
                    ("point_cloud", "points", shape.points, s.points),
                    ("agent_pos", "values", shape.agent_pos_dim, s.agent_pos_dim),
                    ("action", "values", shape.action_dim, s.action_dim),
                ] {
                    if got != want {
                        diffs.push(format!("{what} has {got} {unit} where the earlier steps have {want}"));
                    }
                }
                let diffs = diffs.join(", ");
                return Err(DataError::Shape {
                    path: self.path.clone(),
                    detail: format!("episode {index} step {t}: {diffs}"),
                });
            }
        }
        let log_time = (t as u64).checked_mul(self.dt_ns).filter(|&ns| ns / 1_000_000_000 <= u32::MAX as u64);
        let Some(log_time) = log_time else {
            return Err(self.invalid(format!("episode {index} step {t}: step time overflows the timestamp")));
        };
        let mut buf = std::mem::take(&mut self.buf);
        let frame_id = self.info.frame_id.clone();
        let result = (|| {
            schema::encode_point_cloud(step.point_cloud, log_time, &frame_id, &mut buf);
            self.put(channels[0], t, log_time, &buf)?;
            for (i, msg) in [(1, step.agent_pos), (2, step.action)] {
                encode(&Vector { data: msg.to_vec() }, &mut buf);
                self.put(channels[i], t, log_time, &buf)?;
            }
            encode(&Scalar { data: step.reward }, &mut buf);
            self.put(channels[3], t, log_time, &buf)?;
            encode(&Flag { data: step.success }, &mut buf);
            self.put(channels[4], t, log_time, &buf)
        })();
        self.buf = buf;
        result?;
        let ep = self.current.as_mut().expect("checked above");
        ep.steps += 1;
        ep.any_success |= step.success;
        self.total_steps += 1;
        Ok(())
    }

    fn put(&mut self, channel_id: u16, sequence: u32, time: u64, data: &[u8]) -> Result<()> {
        let header = MessageHeader { channel_id, sequence, log_time: time, publish_time: time };
        let tmp = self.tmp.clone();
        self.mcap().write_to_known_channel(&header, data).map_err(|e| write_error(&tmp, "message", &e))
    }

    /// Closes the open episode: writes its `afro.episode` record, which also closes its last chunk (so no chunk
    /// holds two episodes' messages).
    pub fn end_episode(&mut self) -> Result<()> {
        let index = self.episodes;
        let Some(ep) = self.current.take() else {
            return Err(self.invalid("end_episode: no episode is open".to_string()));
        };
        if ep.steps == 0 {
            self.current = Some(ep);
            return Err(self.invalid(format!("end_episode: episode {index} has no steps")));
        }
        let mut m = ep.info.extra.clone();
        m.insert("index".into(), index.to_string());
        m.insert("length".into(), ep.steps.to_string());
        m.insert("seed".into(), ep.info.seed.to_string());
        m.insert("success".into(), ep.info.success.unwrap_or(ep.any_success).to_string());
        m.insert("tries".into(), ep.info.tries.to_string());
        let tmp = self.tmp.clone();
        self.mcap()
            .write_metadata(&Metadata { name: EPISODE_METADATA.to_string(), metadata: m })
            .map_err(|e| write_error(&tmp, "metadata", &e))?;
        self.episodes += 1;
        Ok(())
    }

    /// Writes `afro.dataset` and the summary section, syncs the file and renames it onto the final path.
    pub fn finish(mut self) -> Result<()> {
        if self.current.is_some() {
            return Err(self.invalid(format!("finish: episode {} is still open (end_episode first)", self.episodes)));
        }
        let shape = self.shape.unwrap_or_default();
        let info = &self.info;
        let mut m = info.extra.clone();
        for (k, v) in &info.camera {
            m.insert(format!("{CAMERA_PREFIX}{k}"), v.clone());
        }
        for (k, v) in [
            ("format", FORMAT.to_string()),
            ("format_version", FORMAT_VERSION.to_string()),
            ("task", info.task.clone()),
            ("episodes", self.episodes.to_string()),
            ("total_steps", self.total_steps.to_string()),
            ("seed", info.seed.to_string()),
            ("generator", info.generator.clone()),
            ("dt", info.dt.to_string()),
            ("dt_ns", self.dt_ns.to_string()),
            ("frame_id", info.frame_id.clone()),
            ("points", shape.points.to_string()),
            ("agent_pos_dim", shape.agent_pos_dim.to_string()),
            ("action_dim", shape.action_dim.to_string()),
        ] {
            m.insert(k.to_string(), v);
        }
        let tmp = self.tmp.clone();
        let mut mcap = self.mcap.take().expect("the mcap writer lives until finish");
        mcap.write_metadata(&Metadata { name: DATASET_METADATA.to_string(), metadata: m })
            .map_err(|e| write_error(&tmp, "metadata", &e))?;
        mcap.finish().map_err(|e| write_error(&tmp, "summary", &e))?;
        let file = mcap.into_inner().into_inner().map_err(|e| DataError::io(&tmp, "write", e.into_error()))?;
        file.sync_all().map_err(|e| DataError::io(&tmp, "sync", e))?;
        drop(file);
        std::fs::rename(&tmp, &self.path).map_err(|e| DataError::io(&self.path, "rename onto", e))?;
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // Make the rename itself durable; best effort (not every filesystem lets a directory be synced).
            let _ = File::open(dir).and_then(|d| d.sync_all());
        }
        Ok(())
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if let Some(mcap) = self.mcap.take() {
            // Not finished: take the file back without writing a summary, then remove it.
            drop(mcap.into_inner());
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn encode(m: &impl prost::Message, buf: &mut Vec<u8>) {
    buf.clear();
    m.encode(buf).expect("a Vec grows as needed");
}

fn write_error(tmp: &Path, what: &str, e: &mcap::McapError) -> DataError {
    match e {
        mcap::McapError::Io(io) => DataError::Io {
            path: tmp.to_path_buf(),
            action: "write",
            err: std::io::Error::new(io.kind(), io.to_string()),
        },
        e => DataError::Invalid { path: tmp.to_path_buf(), detail: format!("writing the {what}: {}", describe(e)) },
    }
}
