//! Demonstrations in memory: every episode of one or more MCAP files, and the error type of the data pipeline.

use afro_data::{DatasetInfo, DatasetReader, Episode, Shape};
use std::path::{Path, PathBuf};

/// What can go wrong between a dataset file and a batch. Each message says the cause and, where there is one, the
/// file (and episode) it is about.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// Reading the file failed: missing, not MCAP, truncated, corrupt (the message names the file).
    #[error(transparent)]
    Read(#[from] afro_data::DataError),
    #[error("no dataset files given")]
    NoFiles,
    #[error("{}: the file holds no episodes", path.display())]
    NoEpisodes { path: PathBuf },
    #[error("{} episode {episode}: {len} frames, fewer than the {need} that {what} needs", path.display())]
    TooShort { path: PathBuf, episode: usize, len: usize, need: usize, what: String },
    /// Two files of one dataset that cannot be stacked together.
    #[error("{} and {} do not agree: {detail}", first.display(), second.display())]
    Mismatch { first: PathBuf, second: PathBuf, detail: String },
    /// A flat slice whose length is not a whole number of rows of the normaliser's channels.
    #[error("{what}: {len} values is not a whole number of rows of {channels} channels")]
    Length { what: &'static str, len: usize, channels: usize },
    /// A normaliser fitted on other data than the one it is applied to.
    #[error("{what}: the normaliser has {normalizer} channels, the data {data}")]
    Channels { what: &'static str, normalizer: usize, data: usize },
    #[error("{what}: value {index} is {value}, not a finite number")]
    NonFinite { what: &'static str, index: usize, value: f32 },
    /// Settings that cannot work (a window length, a batch size, ...).
    #[error("{0}")]
    Config(String),
    #[error("the dataset has {windows} windows, fewer than one batch of {batch_size}")]
    TooFewWindows { windows: usize, batch_size: usize },
    #[error("normaliser JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The background batch builder died (a panic in a sampler).
    #[error("the batch-building thread stopped: {0}")]
    Thread(String),
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// All episodes of a dataset, decoded.
#[derive(Debug, Clone)]
pub struct Demos {
    /// The first file's `afro.dataset` record (all files agree on task and shape).
    pub info: DatasetInfo,
    pub shape: Shape,
    pub episodes: Vec<Episode>,
    /// The files read, in order.
    pub files: Vec<PathBuf>,
    /// For each episode, the index in `files` of the file it came from.
    pub episode_file: Vec<usize>,
}

impl Demos {
    /// Reads every episode of one file into memory.
    pub fn load(path: &Path) -> Result<Demos> {
        let reader = DatasetReader::open(path)?;
        if reader.num_episodes() == 0 {
            return Err(DataError::NoEpisodes { path: path.to_path_buf() });
        }
        let episodes = (0..reader.num_episodes()).map(|e| reader.episode(e)).collect::<Result<Vec<_>, _>>()?;
        Ok(Demos {
            info: reader.info().clone(),
            shape: reader.shape(),
            episode_file: vec![0; episodes.len()],
            episodes,
            files: vec![path.to_path_buf()],
        })
    }

    /// Reads several files of the same task and shapes, episodes in file order.
    pub fn load_many(paths: &[PathBuf]) -> Result<Demos> {
        let (first, rest) = paths.split_first().ok_or(DataError::NoFiles)?;
        let mut demos = Demos::load(first)?;
        for path in rest {
            let more = Demos::load(path)?;
            let mismatch = |detail: String| DataError::Mismatch { first: first.clone(), second: path.clone(), detail };
            if more.info.task != demos.info.task {
                return Err(mismatch(format!("task `{}` vs `{}`", demos.info.task, more.info.task)));
            }
            if more.shape != demos.shape {
                return Err(mismatch(format!("shape {:?} vs {:?}", demos.shape, more.shape)));
            }
            let file = demos.files.len();
            demos.files.push(path.clone());
            demos.episode_file.extend(std::iter::repeat_n(file, more.episodes.len()));
            demos.episodes.extend(more.episodes);
        }
        Ok(demos)
    }

    /// These demos less their last `n` episodes (the held-out ones); an error if none would be left.
    pub fn without_last(&self, n: usize) -> Result<Demos> {
        if n >= self.episodes.len() {
            return Err(DataError::Config(format!(
                "holding out {n} of {} episodes leaves none to train on",
                self.episodes.len()
            )));
        }
        let keep = self.episodes.len() - n;
        let mut kept = self.clone();
        kept.episodes.truncate(keep);
        kept.episode_file.truncate(keep);
        Ok(kept)
    }

    /// Total steps of all episodes.
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// The file episode `e` came from (empty for demos built in memory).
    pub fn source(&self, e: usize) -> &Path {
        self.episode_file.get(e).and_then(|&f| self.files.get(f)).map_or(Path::new(""), PathBuf::as_path)
    }

    /// An error unless every episode has at least `need` frames; `what` says what needs them.
    pub fn require_len(&self, need: usize, what: &str) -> Result<()> {
        match self.episodes.iter().enumerate().find(|(_, ep)| ep.len() < need) {
            None => Ok(()),
            Some((e, ep)) => Err(DataError::TooShort {
                path: self.source(e).to_path_buf(),
                episode: ep.meta.index,
                len: ep.len(),
                need,
                what: what.to_string(),
            }),
        }
    }
}
