//! [`DatasetReader`]: a memory-mapped dataset file, its index, and one episode decoded at a time.

use crate::error::{describe, DataError, Result};
use crate::schema::{self, Flag, Scalar, Vector, ENCODING};
use crate::{
    DatasetInfo, Episode, EpisodeMeta, Shape, CAMERA_PREFIX, DATASET_METADATA, EPISODE_KEY, EPISODE_METADATA, FORMAT,
    FORMAT_VERSION, RESERVED_DATASET_KEYS, RESERVED_EPISODE_KEYS, TOPICS, TOPIC_SCHEMAS,
};
use mcap::read::Summary;
use mcap::MAGIC;
use memmap2::Mmap;
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};

/// opcode + length + summary_start + summary_offset_start + summary_crc.
const FOOTER_RECORD_LEN: usize = 1 + 8 + 8 + 8 + 4;

/// Size and layout facts of a file, from its summary section (no chunk decompressed).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileStats {
    /// Bytes on disk.
    pub file_size: u64,
    /// Number of chunks.
    pub chunks: usize,
    /// Compression formats of the chunks (`zstd`, or `` for none).
    pub compression: BTreeSet<String>,
    /// Bytes of the chunk records' payload as stored.
    pub compressed_bytes: u64,
    /// Bytes of the chunk records' payload once decompressed.
    pub uncompressed_bytes: u64,
    /// Messages in the file (statistics record).
    pub messages: u64,
    /// Channels in the file.
    pub channels: usize,
}

/// An open dataset file. [`open`](Self::open) checks the whole index; [`episode`](Self::episode) decompresses
/// only the chunks that hold that episode's channels.
pub struct DatasetReader {
    path: PathBuf,
    map: Mmap,
    summary: Summary,
    info: DatasetInfo,
    shape: Shape,
    episodes: Vec<EpisodeMeta>,
    /// Per episode, its channel ids in the order of [`TOPICS`].
    channels: Vec<[u16; 5]>,
    stats: FileStats,
}

impl std::fmt::Debug for DatasetReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetReader")
            .field("path", &self.path)
            .field("info", &self.info)
            .field("shape", &self.shape)
            .field("episodes", &self.episodes.len())
            .finish_non_exhaustive()
    }
}

impl DatasetReader {
    /// Maps `path`, reads its summary section and metadata, and checks them against the format.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|e| DataError::io(&path, "open", e))?;
        let len = file.metadata().map_err(|e| DataError::io(&path, "stat", e))?.len();
        if len == 0 {
            return Err(DataError::Truncated { path, detail: "the file is empty (0 bytes)".into() });
        }
        // SAFETY: the map is only read. Another process truncating or rewriting the file while it is mapped
        // could change what we read (or fault); the writer never does that to a finished file, it renames a
        // complete temporary file into place.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| DataError::io(&path, "map", e))?;
        let summary = check_envelope(&path, &map)?;
        let ctx = Ctx { path: &path, map: &map };
        let (info, shape, count) = ctx.dataset_metadata(&summary)?;
        let episodes = ctx.episode_metadata(&summary, count)?;
        let channels = ctx.episode_channels(&summary, &episodes)?;
        let stats = FileStats {
            file_size: len,
            chunks: summary.chunk_indexes.len(),
            compression: summary.chunk_indexes.iter().map(|c| c.compression.clone()).collect(),
            compressed_bytes: summary.chunk_indexes.iter().map(|c| c.compressed_size).sum(),
            uncompressed_bytes: summary.chunk_indexes.iter().map(|c| c.uncompressed_size).sum(),
            messages: summary.stats.as_ref().map_or(0, |s| s.message_count),
            channels: summary.channels.len(),
        };
        Ok(DatasetReader { path, map, summary, info, shape, episodes, channels, stats })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `afro.dataset` record.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    /// Sizes shared by every step of the file.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// The `afro.episode` records, by index.
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn stats(&self) -> &FileStats {
        &self.stats
    }

    /// All steps of episode `index`. Only chunks whose index lists one of the episode's channels are
    /// decompressed (with this crate's writer: exactly the episode's own chunks).
    pub fn episode(&self, index: usize) -> Result<Episode> {
        let Some(meta) = self.episodes.get(index) else {
            return Err(DataError::Invalid {
                path: self.path.clone(),
                detail: format!("episode {index} out of range: the file has {} episodes", self.episodes.len()),
            });
        };
        let ids = self.channels[index];
        let (t_len, shape) = (meta.length, self.shape);
        let mut ep = Episode {
            meta: meta.clone(),
            shape,
            point_cloud: vec![0.0; t_len * shape.points * 3],
            agent_pos: vec![0.0; t_len * shape.agent_pos_dim],
            action: vec![0.0; t_len * shape.action_dim],
            reward: vec![0.0; t_len],
            success: vec![false; t_len],
        };
        let mut seen = vec![[false; 5]; t_len];
        let mut chunks: Vec<_> = self
            .summary
            .chunk_indexes
            .iter()
            .filter(|c| {
                c.message_index_offsets.is_empty() || ids.iter().any(|id| c.message_index_offsets.contains_key(id))
            })
            .collect();
        chunks.sort_by_key(|c| c.chunk_start_offset);
        let mut scratch = Vec::new();
        for chunk in chunks {
            let at = chunk.chunk_start_offset;
            let corrupt = |e: &dyn std::error::Error| {
                self.corrupt(format!("chunk at byte offset {at} (episode {index}): {}", describe(e)))
            };
            let messages = self.summary.stream_chunk(&self.map, chunk).map_err(|e| corrupt(&e))?;
            for m in messages {
                let m = m.map_err(|e| corrupt(&e))?;
                let Some(k) = ids.iter().position(|&id| id == m.channel.id) else { continue };
                let topic = TOPICS[k];
                let t = m.sequence as usize;
                let here = || format!("episode {index} step {t} `{topic}` (chunk at byte offset {at})");
                if t >= t_len {
                    return Err(self.corrupt(format!(
                        "{}: sequence {t} is past the episode's length {t_len} (afro.episode record)",
                        here()
                    )));
                }
                if std::mem::replace(&mut seen[t][k], true) {
                    return Err(self.corrupt(format!("{}: two messages for one step", here())));
                }
                let data: &[u8] = &m.data;
                let bad = |e: prost::DecodeError| {
                    self.corrupt(format!("{}: cannot decode {}: {e}", here(), TOPIC_SCHEMAS[k]))
                };
                let shape_err = |what: &str, got: usize, want: usize| DataError::Shape {
                    path: self.path.clone(),
                    detail: format!("{}: {got} {what} where the file's afro.dataset record says {want}", here()),
                };
                match k {
                    0 => {
                        scratch.clear();
                        let n = schema::decode_point_cloud(data, &mut scratch)
                            .map_err(|e| self.corrupt(format!("{}: {e}", here())))?;
                        if n != shape.points {
                            return Err(shape_err("points", n, shape.points));
                        }
                        let w = shape.points * 3;
                        ep.point_cloud[t * w..(t + 1) * w].copy_from_slice(&scratch);
                    }
                    1 | 2 => {
                        let v = <Vector as prost::Message>::decode(data).map_err(bad)?.data;
                        let (dst, d) = if k == 1 {
                            (&mut ep.agent_pos, shape.agent_pos_dim)
                        } else {
                            (&mut ep.action, shape.action_dim)
                        };
                        if v.len() != d {
                            return Err(shape_err("values", v.len(), d));
                        }
                        dst[t * d..(t + 1) * d].copy_from_slice(&v);
                    }
                    3 => ep.reward[t] = <Scalar as prost::Message>::decode(data).map_err(bad)?.data,
                    _ => ep.success[t] = <Flag as prost::Message>::decode(data).map_err(bad)?.data,
                }
            }
        }
        for (t, s) in seen.iter().enumerate() {
            if let Some(k) = s.iter().position(|&x| !x) {
                return Err(DataError::Missing {
                    path: self.path.clone(),
                    detail: format!("episode {index} step {t} has no `{}` message", TOPICS[k]),
                });
            }
        }
        Ok(ep)
    }

    fn corrupt(&self, detail: String) -> DataError {
        DataError::Corrupt { path: self.path.clone(), detail }
    }
}

/// Magic bytes at both ends, the footer, the summary section.
fn check_envelope(path: &Path, map: &[u8]) -> Result<Summary> {
    let len = map.len();
    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<Vec<_>>().join(" ");
    if len < MAGIC.len() {
        return Err(if MAGIC.starts_with(map) {
            DataError::Truncated { path: path.into(), detail: format!("the file is {len} bytes, a partial MCAP magic") }
        } else {
            DataError::NotMcap {
                path: path.into(),
                detail: format!("it starts with {} (the MCAP magic is {})", hex(map), hex(MAGIC)),
            }
        });
    }
    if !map.starts_with(MAGIC) {
        return Err(DataError::NotMcap {
            path: path.into(),
            detail: format!(
                "it starts with {} at byte offset 0 (the MCAP magic is {})",
                hex(&map[..MAGIC.len()]),
                hex(MAGIC)
            ),
        });
    }
    let footer_at = len.saturating_sub(MAGIC.len() + FOOTER_RECORD_LEN);
    if len < 2 * MAGIC.len() + FOOTER_RECORD_LEN || !map.ends_with(MAGIC) || map[footer_at] != mcap::records::op::FOOTER
    {
        return Err(DataError::Truncated {
            path: path.into(),
            detail: format!(
                "the file is {len} bytes and does not end with an MCAP footer record and end magic (expected at byte \
                 offsets {footer_at} and {}); the write was interrupted or the file was cut short",
                len.saturating_sub(MAGIC.len())
            ),
        });
    }
    let footer = mcap::read::footer(map).map_err(|e| DataError::Corrupt {
        path: path.into(),
        detail: format!("footer record at byte offset {footer_at}: {}", describe(&e)),
    })?;
    let start = footer.summary_start;
    if start == 0 {
        return Err(DataError::Missing {
            path: path.into(),
            detail: "it has no summary section (no chunk index to seek with)".into(),
        });
    }
    if start as usize >= footer_at {
        return Err(DataError::Corrupt {
            path: path.into(),
            detail: format!(
                "the footer puts the summary section at byte offset {start}, past its own offset {footer_at}"
            ),
        });
    }
    let summary = Summary::read(map)
        .map_err(|e| DataError::Corrupt {
            path: path.into(),
            detail: format!("summary section at byte offset {start}: {}", describe(&e)),
        })?
        .ok_or_else(|| DataError::Missing { path: path.into(), detail: "it has no summary section".into() })?;
    for c in &summary.chunk_indexes {
        if c.chunk_start_offset.saturating_add(c.chunk_length) > start {
            return Err(DataError::Corrupt {
                path: path.into(),
                detail: format!(
                    "the chunk index lists a chunk at byte offset {} of {} bytes, past the data section's end at {start}",
                    c.chunk_start_offset, c.chunk_length
                ),
            });
        }
    }
    let messages = summary.stats.as_ref().map_or(0, |s| s.message_count);
    if summary.chunk_indexes.is_empty() && messages > 0 {
        return Err(DataError::Missing { path: path.into(), detail: "its summary section has no chunk index".into() });
    }
    Ok(summary)
}

struct Ctx<'a> {
    path: &'a Path,
    map: &'a [u8],
}

impl Ctx<'_> {
    fn missing(&self, detail: String) -> DataError {
        DataError::Missing { path: self.path.into(), detail }
    }

    fn corrupt(&self, detail: String) -> DataError {
        DataError::Corrupt { path: self.path.into(), detail }
    }

    fn records(&self, summary: &Summary, name: &str) -> Result<Vec<BTreeMap<String, String>>> {
        let mut out = Vec::new();
        for idx in summary.metadata_indexes.iter().filter(|m| m.name == name) {
            let m = mcap::read::metadata(self.map, idx).map_err(|e| {
                self.corrupt(format!("metadata record `{name}` at byte offset {}: {}", idx.offset, describe(&e)))
            })?;
            out.push(m.metadata);
        }
        Ok(out)
    }

    fn get<'m>(&self, m: &'m BTreeMap<String, String>, record: &str, key: &str) -> Result<&'m str> {
        m.get(key)
            .map(|s| s.as_str())
            .ok_or_else(|| self.missing(format!("its `{record}` metadata record has no `{key}` key")))
    }

    fn parse<T: std::str::FromStr>(
        &self,
        m: &BTreeMap<String, String>,
        record: &str,
        key: &str,
        what: &str,
    ) -> Result<T> {
        let v = self.get(m, record, key)?;
        v.parse().map_err(|_| self.corrupt(format!("`{record}` key `{key}` = `{v}` is not {what}")))
    }

    fn dataset_metadata(&self, summary: &Summary) -> Result<(DatasetInfo, Shape, usize)> {
        let records = self.records(summary, DATASET_METADATA)?;
        let m = match records.as_slice() {
            [m] => m,
            [] => return Err(self.missing(format!("it has no `{DATASET_METADATA}` metadata record"))),
            _ => return Err(self.corrupt(format!("it has {} `{DATASET_METADATA}` metadata records", records.len()))),
        };
        let r = DATASET_METADATA;
        let format = self.get(m, r, "format")?;
        if format != FORMAT {
            return Err(self.missing(format!("its `{r}` record has format `{format}`, expected `{FORMAT}`")));
        }
        let version: u32 = self.parse(m, r, "format_version", "an unsigned integer")?;
        if version > FORMAT_VERSION {
            return Err(DataError::Invalid {
                path: self.path.into(),
                detail: format!("format version {version} is newer than this reader's ({FORMAT_VERSION}); update afro"),
            });
        }
        let int = "an unsigned integer";
        let info = DatasetInfo {
            task: self.get(m, r, "task")?.to_string(),
            seed: self.parse(m, r, "seed", int)?,
            generator: self.get(m, r, "generator")?.to_string(),
            dt: self.parse(m, r, "dt", "a number")?,
            frame_id: self.get(m, r, "frame_id")?.to_string(),
            camera: m
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(CAMERA_PREFIX).map(|k| (k.to_string(), v.clone())))
                .collect(),
            extra: m
                .iter()
                .filter(|(k, _)| !RESERVED_DATASET_KEYS.contains(&k.as_str()) && !k.starts_with(CAMERA_PREFIX))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        };
        let shape = Shape {
            points: self.parse(m, r, "points", int)?,
            agent_pos_dim: self.parse(m, r, "agent_pos_dim", int)?,
            action_dim: self.parse(m, r, "action_dim", int)?,
        };
        let count = self.parse(m, r, "episodes", int)?;
        Ok((info, shape, count))
    }

    fn episode_metadata(&self, summary: &Summary, count: usize) -> Result<Vec<EpisodeMeta>> {
        let r = EPISODE_METADATA;
        let mut by_index: BTreeMap<usize, EpisodeMeta> = BTreeMap::new();
        for m in self.records(summary, r)? {
            let meta = EpisodeMeta {
                index: self.parse(&m, r, "index", "an unsigned integer")?,
                length: self.parse(&m, r, "length", "an unsigned integer")?,
                seed: self.parse(&m, r, "seed", "an unsigned integer")?,
                success: self.parse(&m, r, "success", "`true` or `false`")?,
                tries: self.parse(&m, r, "tries", "an unsigned integer")?,
                extra: m
                    .iter()
                    .filter(|(k, _)| !RESERVED_EPISODE_KEYS.contains(&k.as_str()))
                    .map(|(k, v)| (k.clone(), v.clone()))
                    .collect(),
            };
            let i = meta.index;
            if by_index.insert(i, meta).is_some() {
                return Err(self.corrupt(format!("episode {i} has two `{r}` metadata records")));
            }
        }
        if let Some(i) = (0..count).find(|i| !by_index.contains_key(i)) {
            return Err(self.missing(format!("episode {i} of {count} has no `{r}` metadata record")));
        }
        if by_index.len() > count {
            let extra = by_index.keys().find(|&&i| i >= count).copied().unwrap_or(count);
            return Err(self.corrupt(format!(
                "there is an `{r}` record for episode {extra} but `{DATASET_METADATA}` says {count} episodes"
            )));
        }
        Ok(by_index.into_values().collect())
    }

    fn episode_channels(&self, summary: &Summary, episodes: &[EpisodeMeta]) -> Result<Vec<[u16; 5]>> {
        let mut table: Vec<[Option<u16>; 5]> = vec![[None; 5]; episodes.len()];
        for ch in summary.channels.values() {
            let Some(k) = TOPICS.iter().position(|t| *t == ch.topic) else { continue };
            let Some(e) = ch.metadata.get(EPISODE_KEY) else {
                return Err(self.missing(format!("channel {} (`{}`) has no `{EPISODE_KEY}` metadata", ch.id, ch.topic)));
            };
            let e: usize = e.parse().map_err(|_| {
                self.corrupt(format!("channel {} (`{}`) has `{EPISODE_KEY}` = `{e}`, not an index", ch.id, ch.topic))
            })?;
            let Some(slot) = table.get_mut(e) else {
                return Err(self.corrupt(format!(
                    "channel {} (`{}`) is of episode {e} but the file has {} episodes",
                    ch.id,
                    ch.topic,
                    episodes.len()
                )));
            };
            let want = TOPIC_SCHEMAS[k];
            match &ch.schema {
                Some(s) if s.name == want && s.encoding == ENCODING && ch.message_encoding == ENCODING => {}
                s => {
                    let got =
                        s.as_ref().map_or("no schema".to_string(), |s| format!("schema `{}` ({})", s.name, s.encoding));
                    return Err(self.corrupt(format!(
                        "channel {} (`{}`, episode {e}) has {got} and message encoding `{}`; expected `{want}` (protobuf)",
                        ch.id, ch.topic, ch.message_encoding
                    )));
                }
            }
            if slot[k].replace(ch.id).is_some() {
                return Err(self.corrupt(format!("episode {e} has two `{}` channels", ch.topic)));
            }
        }
        let counts = summary.stats.as_ref().map(|s| &s.channel_message_counts);
        let mut out = Vec::with_capacity(table.len());
        for (e, row) in table.iter().enumerate() {
            let mut ids = [0u16; 5];
            for k in 0..5 {
                let Some(id) = row[k] else {
                    return Err(self.missing(format!("episode {e} has no `{}` channel", TOPICS[k])));
                };
                ids[k] = id;
                if let Some(&n) = counts.and_then(|c| c.get(&id)) {
                    if n as usize != episodes[e].length {
                        return Err(self.corrupt(format!(
                            "episode {e} has {n} `{}` messages but its `{EPISODE_METADATA}` record says length {}",
                            TOPICS[k], episodes[e].length
                        )));
                    }
                }
            }
            out.push(ids);
        }
        Ok(out)
    }
}
