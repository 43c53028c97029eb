//! The dataset format end to end: bit-exact round trips, the atomic write, and one clear error per kind of bad
//! file (missing, not MCAP, truncated, corrupt, incomplete, inconsistent shapes).

use afro_data::schema::{self, Flag, Scalar, Vector};
use afro_data::{
    DataError, DatasetInfo, DatasetReader, DatasetWriter, EpisodeInfo, Shape, Step, DATASET_METADATA, EPISODE_METADATA,
    TOPICS,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

fn tmp_dir() -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "afro-data-test-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// splitmix64: deterministic test data without a dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Any f32 bit pattern at all (NaN payloads, infinities, subnormals, -0.0 included): the format must keep
    /// every bit.
    fn any_f32(&mut self) -> f32 {
        f32::from_bits(self.next() as u32)
    }

    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.any_f32()).collect()
    }
}

struct StepData {
    points: Vec<[f32; 3]>,
    agent_pos: Vec<f32>,
    action: Vec<f32>,
    reward: f32,
    success: bool,
}

fn random_episode(rng: &mut Rng, len: usize, shape: Shape) -> Vec<StepData> {
    (0..len)
        .map(|_| StepData {
            points: (0..shape.points).map(|_| [rng.any_f32(), rng.any_f32(), rng.any_f32()]).collect(),
            agent_pos: rng.vec(shape.agent_pos_dim),
            action: rng.vec(shape.action_dim),
            reward: rng.any_f32(),
            success: rng.next().is_multiple_of(3),
        })
        .collect()
}

fn info() -> DatasetInfo {
    let mut info = DatasetInfo::new("reach-v3", 42, "afro-data tests", 0.0125);
    info.camera.insert("fovy".into(), "45".into());
    info.camera.insert("pos".into(), "0.5 -0.2 1.1".into());
    info.extra.insert("policy".into(), "scripted".into());
    info
}

fn write(path: &Path, episodes: &[Vec<StepData>]) {
    let mut w = DatasetWriter::create(path, info()).unwrap();
    for (e, steps) in episodes.iter().enumerate() {
        let mut extra = BTreeMap::new();
        extra.insert("camera_jitter".to_string(), format!("{e}"));
        w.begin_episode(EpisodeInfo { seed: 100 + e as u64, tries: e as u32 + 1, success: None, extra }).unwrap();
        for s in steps {
            w.write_step(&Step {
                point_cloud: &s.points,
                agent_pos: &s.agent_pos,
                action: &s.action,
                reward: s.reward,
                success: s.success,
            })
            .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn round_trip_is_bit_exact() {
    let dir = tmp_dir();
    let path = dir.join("demos.mcap");
    let shape = Shape { points: 64, agent_pos_dim: 4, action_dim: 3 };
    let mut rng = Rng(7);
    let episodes: Vec<_> = [5, 1, 12].iter().map(|&len| random_episode(&mut rng, len, shape)).collect();
    write(&path, &episodes);

    let r = DatasetReader::open(&path).unwrap();
    assert_eq!(r.info(), &info());
    assert_eq!(r.shape(), shape);
    assert_eq!(r.num_episodes(), 3);
    assert_eq!(r.stats().compression.iter().collect::<Vec<_>>(), ["zstd"]);
    assert!(r.stats().chunks >= 3, "{:?}", r.stats());
    assert_eq!(r.stats().messages, 5 * 18);
    // Read in another order than written: random access by episode.
    for e in [2, 0, 1] {
        let ep = r.episode(e).unwrap();
        let want = &episodes[e];
        let meta = &r.episodes()[e];
        assert_eq!((meta.index, meta.length, meta.seed, meta.tries), (e, want.len(), 100 + e as u64, e as u32 + 1));
        assert_eq!(meta.success, want.iter().any(|s| s.success));
        assert_eq!(meta.extra.get("camera_jitter").map(String::as_str), Some(format!("{e}").as_str()));
        assert_eq!(ep.meta, *meta);
        assert_eq!(ep.len(), want.len());
        let flat_points: Vec<f32> = want.iter().flat_map(|s| s.points.iter().flatten().copied()).collect();
        assert_eq!(bits(&ep.point_cloud), bits(&flat_points));
        assert_eq!(ep.point_cloud.len(), want.len() * shape.points * 3);
        assert_eq!(bits(&ep.agent_pos), bits(&want.iter().flat_map(|s| s.agent_pos.clone()).collect::<Vec<_>>()));
        assert_eq!(bits(&ep.action), bits(&want.iter().flat_map(|s| s.action.clone()).collect::<Vec<_>>()));
        assert_eq!(bits(&ep.reward), bits(&want.iter().map(|s| s.reward).collect::<Vec<_>>()));
        assert_eq!(ep.success, want.iter().map(|s| s.success).collect::<Vec<_>>());
        assert_eq!(bits(ep.points_at(0)), bits(&flat_points[..shape.points * 3]));
    }
    let err = r.episode(3).unwrap_err();
    assert!(matches!(err, DataError::Invalid { .. }) && err.to_string().contains("out of range"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Each chunk holds one episode's channels, and message times are `step * dt` with `sequence = step`.
#[test]
fn chunks_never_span_episodes_and_times_are_step_times() {
    let dir = tmp_dir();
    let path = dir.join("big.mcap");
    // ~1.6 MB of incompressible clouds in episode 1: more than one 1 MiB chunk.
    let shape = Shape { points: 512, agent_pos_dim: 2, action_dim: 2 };
    let mut rng = Rng(3);
    let episodes: Vec<_> = [3, 260, 4].iter().map(|&len| random_episode(&mut rng, len, shape)).collect();
    write(&path, &episodes);
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::read::Summary::read(&bytes).unwrap().unwrap();
    let episode_of = |id: &u16| summary.channels[id].metadata["episode"].parse::<usize>().unwrap();
    let mut chunks_per_episode = [0; 3];
    for c in &summary.chunk_indexes {
        let eps: std::collections::BTreeSet<usize> = c.message_index_offsets.keys().map(episode_of).collect();
        assert_eq!(eps.len(), 1, "chunk at {} holds episodes {eps:?}", c.chunk_start_offset);
        chunks_per_episode[*eps.first().unwrap()] += 1;
        assert_eq!(c.compression, "zstd");
    }
    assert_eq!(chunks_per_episode[0], 1);
    assert!(chunks_per_episode[1] >= 2, "{chunks_per_episode:?}");
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(m.log_time, m.sequence as u64 * 12_500_000, "{}", m.channel.topic);
        assert_eq!(m.publish_time, m.log_time);
    }
    let r = DatasetReader::open(&path).unwrap();
    let ep = r.episode(1).unwrap();
    let flat: Vec<f32> = episodes[1].iter().flat_map(|s| s.points.iter().flatten().copied()).collect();
    assert_eq!(bits(&ep.point_cloud), bits(&flat));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn episodes_decode_only_their_own_chunks() {
    let dir = tmp_dir();
    let path = dir.join("demos.mcap");
    let shape = Shape { points: 16, agent_pos_dim: 2, action_dim: 2 };
    let mut rng = Rng(11);
    let episodes: Vec<_> = [4, 4].iter().map(|&len| random_episode(&mut rng, len, shape)).collect();
    write(&path, &episodes);
    // Damage the middle of episode 0's (only) chunk: episode 1 still reads, episode 0 names the chunk.
    let mut bytes = std::fs::read(&path).unwrap();
    let summary = mcap::read::Summary::read(&bytes).unwrap().unwrap();
    let first = summary.chunk_indexes.iter().min_by_key(|c| c.chunk_start_offset).unwrap();
    let mid = (first.chunk_start_offset + first.chunk_length / 2) as usize;
    for b in &mut bytes[mid..mid + 8] {
        *b ^= 0x5a;
    }
    std::fs::write(&path, &bytes).unwrap();
    let r = DatasetReader::open(&path).unwrap();
    assert_eq!(r.episode(1).unwrap().len(), 4);
    let err = r.episode(0).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::Corrupt { .. }), "{msg}");
    assert!(
        msg.contains(&format!("chunk at byte offset {}", first.chunk_start_offset)) && msg.contains("episode 0"),
        "{msg}"
    );
    assert!(msg.contains(path.to_str().unwrap()), "{msg}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn writes_are_atomic() {
    let dir = tmp_dir();
    let path = dir.join("demos.mcap");
    let tmp = dir.join("demos.mcap.tmp");
    let shape = Shape { points: 4, agent_pos_dim: 1, action_dim: 1 };
    let steps = random_episode(&mut Rng(1), 3, shape);
    fn step(s: &StepData) -> Step<'_> {
        Step { point_cloud: &s.points, agent_pos: &s.agent_pos, action: &s.action, reward: 0.0, success: false }
    }

    // Finished: nothing under the final name until finish, then only the final file.
    let mut w = DatasetWriter::create(&path, info()).unwrap();
    w.begin_episode(EpisodeInfo::default()).unwrap();
    for s in &steps {
        w.write_step(&step(s)).unwrap();
    }
    w.end_episode().unwrap();
    assert!(!path.exists() && tmp.exists());
    w.finish().unwrap();
    assert!(path.exists() && !tmp.exists());
    let before = std::fs::read(&path).unwrap();

    // Dropped mid-episode (an error or a panic upstream): no temporary file, the old final file untouched.
    let mut w = DatasetWriter::create(&path, info()).unwrap();
    w.begin_episode(EpisodeInfo::default()).unwrap();
    w.write_step(&step(&steps[0])).unwrap();
    assert!(tmp.exists());
    drop(w);
    assert!(!tmp.exists());
    assert_eq!(std::fs::read(&path).unwrap(), before);

    // Dropped before any episode, with no earlier file: nothing at all.
    let fresh = dir.join("never.mcap");
    drop(DatasetWriter::create(&fresh, info()).unwrap());
    assert!(!fresh.exists() && !dir.join("never.mcap.tmp").exists());

    // A panic while writing unwinds through the writer's drop.
    let p2 = dir.join("panicked.mcap");
    let result = std::panic::catch_unwind(|| {
        let mut w = DatasetWriter::create(&p2, info()).unwrap();
        w.begin_episode(EpisodeInfo::default()).unwrap();
        panic!("generator failed");
    });
    assert!(result.is_err());
    assert!(!p2.exists() && !dir.join("panicked.mcap.tmp").exists());
    std::fs::remove_dir_all(dir).unwrap();
}

fn valid_file(dir: &Path) -> PathBuf {
    let path = dir.join("ok.mcap");
    let shape = Shape { points: 8, agent_pos_dim: 2, action_dim: 2 };
    let mut rng = Rng(5);
    let episodes: Vec<_> = [3, 2].iter().map(|&len| random_episode(&mut rng, len, shape)).collect();
    write(&path, &episodes);
    path
}

fn open_err(path: &Path) -> DataError {
    let err = DatasetReader::open(path).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains(path.to_str().unwrap()), "the error names the file: {msg}");
    assert!(!msg.contains('\n'), "one line: {msg}");
    err
}

#[test]
fn bad_files_give_one_clear_error() {
    let dir = tmp_dir();
    let path = valid_file(&dir);
    let bytes = std::fs::read(&path).unwrap();

    let missing = dir.join("nope.mcap");
    let err = open_err(&missing);
    assert!(matches!(err, DataError::NotFound { .. }) && err.to_string().ends_with("no such file"), "{err}");

    let half = dir.join("half.mcap");
    std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let err = open_err(&half);
    assert!(matches!(err, DataError::Truncated { .. }), "{err}");
    assert!(err.to_string().contains(&format!("is {} bytes", bytes.len() / 2)), "{err}");

    let empty = dir.join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(open_err(&empty), DataError::Truncated { .. }));

    let magic = dir.join("magic.mcap");
    let mut b = bytes.clone();
    b[1] ^= 0xff;
    b[3] ^= 0xff;
    std::fs::write(&magic, &b).unwrap();
    let err = open_err(&magic);
    assert!(matches!(err, DataError::NotMcap { .. }) && err.to_string().contains("byte offset 0"), "{err}");

    let text = dir.join("notes.mcap");
    std::fs::write(&text, "episodes: 3\n").unwrap();
    assert!(matches!(open_err(&text), DataError::NotMcap { .. }));

    let tail = dir.join("tail.mcap");
    let mut b = bytes.clone();
    let n = b.len();
    b[n - 3] ^= 0xff;
    std::fs::write(&tail, &b).unwrap();
    assert!(matches!(open_err(&tail), DataError::Truncated { .. }));

    // A damaged summary section: the CRC of the summary fails, and the error says where the summary is.
    let summary_start = mcap::read::footer(&bytes).unwrap().summary_start as usize;
    let summ = dir.join("summary.mcap");
    let mut b = bytes.clone();
    b[summary_start + 20] ^= 0xff;
    std::fs::write(&summ, &b).unwrap();
    let err = open_err(&summ);
    assert!(matches!(err, DataError::Corrupt { .. }), "{err}");
    assert!(err.to_string().contains(&format!("summary section at byte offset {summary_start}")), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn writer_rejects_inconsistent_shapes_and_misuse() {
    let dir = tmp_dir();
    let path = dir.join("shapes.mcap");
    fn step<'a>(p: &'a [[f32; 3]], a: &'a [f32]) -> Step<'a> {
        Step { point_cloud: p, agent_pos: &[1.0, 2.0], action: a, reward: 0.0, success: false }
    }
    let (p8, p7) = (&[[0.0f32; 3]; 8][..], &[[0.0f32; 3]; 7][..]);
    let (a2, a3) = (&[0.0f32; 2][..], &[0.0f32; 3][..]);

    let mut w = DatasetWriter::create(&path, info()).unwrap();
    let err = w.write_step(&step(p8, a2)).unwrap_err();
    assert!(matches!(err, DataError::Invalid { .. }) && err.to_string().contains("no episode is open"), "{err}");
    w.begin_episode(EpisodeInfo::default()).unwrap();
    let err = w.end_episode().unwrap_err();
    assert!(err.to_string().contains("episode 0 has no steps"), "{err}");
    w.write_step(&step(p8, a2)).unwrap();
    let err = w.write_step(&step(p7, a2)).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::Shape { .. }), "{msg}");
    assert!(msg.contains("episode 0 step 1: point_cloud has 7 points where the earlier steps have 8"), "{msg}");
    w.write_step(&step(p8, a2)).unwrap();
    w.end_episode().unwrap();
    w.begin_episode(EpisodeInfo::default()).unwrap();
    let err = w.write_step(&step(p8, a3)).unwrap_err();
    assert!(err.to_string().contains("episode 1 step 0: action has 3 values where the earlier steps have 2"), "{err}");
    let err = w.begin_episode(EpisodeInfo::default()).unwrap_err();
    assert!(err.to_string().contains("episode 1 is still open"), "{err}");
    w.write_step(&step(p8, a2)).unwrap();
    w.end_episode().unwrap();
    w.finish().unwrap();
    let r = DatasetReader::open(&path).unwrap();
    assert_eq!(r.episodes().iter().map(|e| e.length).collect::<Vec<_>>(), [2, 1]);
    assert_eq!(r.shape(), Shape { points: 8, agent_pos_dim: 2, action_dim: 2 });

    let mut bad = info();
    bad.extra.insert("episodes".into(), "9".into());
    let err = DatasetWriter::create(dir.join("x.mcap"), bad).err().unwrap();
    assert!(err.to_string().contains("`episodes` is reserved"), "{err}");
    let mut bad = info();
    bad.dt = 0.0;
    assert!(DatasetWriter::create(dir.join("x.mcap"), bad).is_err());
    assert!(!dir.join("x.mcap.tmp").exists());
    std::fs::remove_dir_all(dir).unwrap();
}

// ---------------------------------------------------------------------------------------------------------------
// Files written by hand with the mcap crate, to reach the reader's checks that our writer never violates.
// ---------------------------------------------------------------------------------------------------------------

struct Hand {
    w: mcap::Writer<std::io::BufWriter<std::fs::File>>,
    schemas: [u16; 5],
}

impl Hand {
    fn new(path: &Path) -> Self {
        let mut w =
            mcap::WriteOptions::new().create(std::io::BufWriter::new(std::fs::File::create(path).unwrap())).unwrap();
        let pc = schema::point_cloud_descriptor_set();
        let afro = schema::afro_descriptor_set();
        let s_pc = w.add_schema("foxglove.PointCloud", "protobuf", &pc).unwrap();
        let s_v = w.add_schema("afro.Vector", "protobuf", &afro).unwrap();
        let s_s = w.add_schema("afro.Scalar", "protobuf", &afro).unwrap();
        let s_f = w.add_schema("afro.Flag", "protobuf", &afro).unwrap();
        Hand { w, schemas: [s_pc, s_v, s_v, s_s, s_f] }
    }

    /// Writes episode `e` with the given points per step, skipping the topics in `skip`.
    fn episode(&mut self, e: usize, points_per_step: &[usize], skip: &[&str]) {
        let meta = BTreeMap::from([("episode".to_string(), e.to_string())]);
        let mut buf = Vec::new();
        for (k, topic) in TOPICS.iter().enumerate() {
            if skip.contains(topic) {
                continue;
            }
            let ch = self.w.add_channel(self.schemas[k], topic, "protobuf", &meta).unwrap();
            for (t, &n) in points_per_step.iter().enumerate() {
                buf.clear();
                use prost::Message;
                match k {
                    0 => schema::encode_point_cloud(&vec![[1.0, 2.0, 3.0]; n], 0, "world", &mut buf),
                    1 | 2 => Vector { data: vec![0.5, 0.25] }.encode(&mut buf).unwrap(),
                    3 => Scalar { data: 1.0 }.encode(&mut buf).unwrap(),
                    _ => Flag { data: true }.encode(&mut buf).unwrap(),
                }
                let header = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: t as u32,
                    log_time: t as u64,
                    publish_time: t as u64,
                };
                self.w.write_to_known_channel(&header, &buf).unwrap();
            }
        }
        let m = [("index", e.to_string()), ("length", points_per_step.len().to_string())]
            .into_iter()
            .chain([("seed", "0".into()), ("success", "true".into()), ("tries", "1".into())])
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        self.w.write_metadata(&mcap::records::Metadata { name: EPISODE_METADATA.into(), metadata: m }).unwrap();
    }

    fn finish(mut self, episodes: usize, points: usize, with_dataset_record: bool) {
        if with_dataset_record {
            let kv = [
                ("format", "afro.episodes".to_string()),
                ("format_version", "1".into()),
                ("task", "hand".into()),
                ("episodes", episodes.to_string()),
                ("seed", "0".into()),
                ("generator", "hand".into()),
                ("dt", "0.1".into()),
                ("frame_id", "world".into()),
                ("points", points.to_string()),
                ("agent_pos_dim", "2".into()),
                ("action_dim", "2".into()),
            ];
            let metadata = kv.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
            self.w.write_metadata(&mcap::records::Metadata { name: DATASET_METADATA.into(), metadata }).unwrap();
        }
        self.w.finish().unwrap();
    }
}

#[test]
fn reader_rejects_inconsistent_shapes() {
    let dir = tmp_dir();
    let path = dir.join("hand.mcap");
    let mut h = Hand::new(&path);
    h.episode(0, &[4, 4, 4], &[]);
    h.episode(1, &[4, 3], &[]);
    h.finish(2, 4, true);
    let r = DatasetReader::open(&path).unwrap();
    assert_eq!(r.episode(0).unwrap().point_cloud.len(), 3 * 4 * 3);
    let err = r.episode(1).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, DataError::Shape { .. }), "{msg}");
    assert!(msg.contains("episode 1 step 1 `/point_cloud`") && msg.contains("3 points where"), "{msg}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn reader_names_missing_topics_and_metadata() {
    let dir = tmp_dir();
    let no_topic = dir.join("no_topic.mcap");
    let mut h = Hand::new(&no_topic);
    h.episode(0, &[4, 4], &[]);
    h.episode(1, &[4, 4], &["/success"]);
    h.finish(2, 4, true);
    let err = open_err(&no_topic);
    assert!(matches!(err, DataError::Missing { .. }), "{err}");
    assert!(err.to_string().contains("episode 1 has no `/success` channel"), "{err}");

    let no_meta = dir.join("no_meta.mcap");
    let mut h = Hand::new(&no_meta);
    h.episode(0, &[4], &[]);
    h.finish(1, 4, false);
    let err = open_err(&no_meta);
    assert!(
        matches!(err, DataError::Missing { .. }) && err.to_string().contains("no `afro.dataset` metadata record"),
        "{err}"
    );

    let short = dir.join("short.mcap");
    let mut h = Hand::new(&short);
    h.episode(0, &[4], &[]);
    h.finish(2, 4, true);
    let err = open_err(&short);
    assert!(err.to_string().contains("episode 1 of 2 has no `afro.episode` metadata record"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn sample_matches_its_documented_formula() {
    let dir = tmp_dir();
    let path = dir.join("sample.mcap");
    afro_data::sample::write_sample(&path).unwrap();
    let r = DatasetReader::open(&path).unwrap();
    assert_eq!(r.num_episodes(), 3);
    assert_eq!(r.info().generator, format!("afro-data sample {}", env!("CARGO_PKG_VERSION")));
    for e in 0..3 {
        let ep = r.episode(e).unwrap();
        assert_eq!(ep.len(), 3 + 2 * e);
        for t in 0..ep.len() {
            for j in 0..8 {
                let p = &ep.points_at(t)[3 * j..3 * j + 3];
                assert_eq!(p, [(100 * e + t) as f32, 0.5 * j as f32, -0.25 * (j + t) as f32]);
            }
            assert_eq!(ep.reward[t], 0.5 * t as f32);
            assert_eq!(ep.success[t], e != 1 && t == ep.len() - 1);
        }
        assert_eq!(ep.meta.success, e != 1);
    }
    std::fs::remove_dir_all(dir).unwrap();
}
