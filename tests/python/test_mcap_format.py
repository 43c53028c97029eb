"""The episode dataset format (data/README.md), read by the official Python MCAP reader and protobuf decoder.

`afro data write-sample OUT` writes a small deterministic dataset; the values here are computed from the
formula documented in data/src/sample.rs, independently of the Rust code:

    3 episodes, episode e has 3 + 2e steps, 8 points per cloud, agent_pos dim 3, action dim 2, dt 0.05 s
    point j of step t of episode e = [100e + t, 0.5j, -0.25(j + t)]
    agent_pos[k] = e + 0.5t + 0.125k, action[k] = 0.25(t - k), reward = 0.5t
    success only at the last step of episodes 0 and 2
"""
from collections import Counter, defaultdict

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import afro

EPISODES, POINTS, AGENT_POS_DIM, ACTION_DIM = 3, 8, 3, 2
DT_NS = 50_000_000
TOPICS = {
    "/point_cloud": "foxglove.PointCloud",
    "/agent_pos": "afro.Vector",
    "/action": "afro.Vector",
    "/reward": "afro.Scalar",
    "/success": "afro.Flag",
}


def length(e):
    return 3 + 2 * e


def points(e, t):
    j = np.arange(POINTS, dtype=np.float64)
    return np.stack([np.full(POINTS, 100.0 * e + t), 0.5 * j, -0.25 * (j + t)], axis=1).astype(np.float32)


def agent_pos(e, t):
    return (e + 0.5 * t + 0.125 * np.arange(AGENT_POS_DIM)).astype(np.float32)


def action(e, t):
    return (0.25 * (t - np.arange(ACTION_DIM))).astype(np.float32)


def success(e, t):
    return e != 1 and t == length(e) - 1


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "sample.mcap"
    assert afro.run(["afro", "data", "write-sample", str(path)]) == 0
    assert not path.with_name("sample.mcap.tmp").exists()
    return path


def test_index_schemas_channels_and_metadata(sample):
    with open(sample, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "the file has a summary section"
        steps = sum(length(e) for e in range(EPISODES))
        assert summary.statistics.message_count == len(TOPICS) * steps
        # One chunk per episode here (the episodes are small), zstd-compressed, each indexed.
        assert len(summary.chunk_indexes) == EPISODES
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert all(c.message_index_offsets for c in summary.chunk_indexes)

        schemas = {s.id: s for s in summary.schemas.values()}
        assert sorted(s.name for s in schemas.values()) == sorted(set(TOPICS.values()))
        assert {s.encoding for s in schemas.values()} == {"protobuf"}

        # One channel per (topic, episode), tagged with the episode index.
        by_episode = defaultdict(dict)
        for ch in summary.channels.values():
            assert ch.message_encoding == "protobuf"
            assert schemas[ch.schema_id].name == TOPICS[ch.topic]
            by_episode[int(ch.metadata["episode"])][ch.topic] = ch.id
        assert sorted(by_episode) == list(range(EPISODES))
        for e, chans in by_episode.items():
            assert set(chans) == set(TOPICS)
            for cid in chans.values():
                assert summary.statistics.channel_message_counts[cid] == length(e)

        meta = list(reader.iter_metadata())
        names = Counter(m.name for m in meta)
        assert names == {"afro.dataset": 1, "afro.episode": EPISODES}
        ds = next(m.metadata for m in meta if m.name == "afro.dataset")
        assert ds["format"] == "afro.episodes" and ds["format_version"] == "1"
        assert ds["task"] == "sample" and ds["seed"] == "7" and ds["episodes"] == str(EPISODES)
        assert ds["generator"].startswith("afro-data sample ")
        assert float(ds["dt"]) == 0.05 and ds["dt_ns"] == str(DT_NS)
        assert (ds["points"], ds["agent_pos_dim"], ds["action_dim"]) == (str(POINTS), str(AGENT_POS_DIM), str(ACTION_DIM))
        assert ds["frame_id"] == "world" and ds["camera.fovy"] == "45" and ds["camera.position"] == "0 0 1.5"
        assert ds["note"] == "deterministic sample"
        eps = sorted((m.metadata for m in meta if m.name == "afro.episode"), key=lambda m: int(m["index"]))
        for e, m in enumerate(eps):
            assert m == {"index": str(e), "length": str(length(e)), "seed": str(1000 + e),
                         "success": "true" if e != 1 else "false", "tries": str(1 + e)}


def test_point_cloud_schema_is_a_self_contained_descriptor_set(sample):
    with open(sample, "rb") as f:
        summary = make_reader(f).get_summary()
    pc = next(s for s in summary.schemas.values() if s.name == "foxglove.PointCloud")
    fds = descriptor_pb2.FileDescriptorSet.FromString(pc.data)
    files = {fd.name for fd in fds.file}
    assert {"foxglove/PointCloud.proto", "foxglove/PackedElementField.proto", "foxglove/Pose.proto",
            "foxglove/Vector3.proto", "foxglove/Quaternion.proto", "google/protobuf/timestamp.proto"} <= files
    # Build the classes with protobuf itself (no mcap_protobuf), dependencies first.
    pool = descriptor_pool.DescriptorPool()
    pending = {fd.name: fd for fd in fds.file}

    def add(name):
        fd = pending.pop(name, None)
        if fd is not None:
            for dep in fd.dependency:
                add(dep)
            pool.Add(fd)

    while pending:
        add(next(iter(pending)))
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.PointCloud"))
    fields = {f.name for f in cls.DESCRIPTOR.fields}
    assert {"timestamp", "frame_id", "pose", "point_stride", "fields", "data"} <= fields


def test_messages_decode_to_the_sample_values(sample):
    seen = Counter()
    with open(sample, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            e, t = int(channel.metadata["episode"]), message.sequence
            assert 0 <= t < length(e)
            assert message.log_time == t * DT_NS and message.publish_time == message.log_time
            seen[channel.topic, e] += 1
            if channel.topic == "/point_cloud":
                assert schema.name == "foxglove.PointCloud"
                assert msg.frame_id == "world" and msg.point_stride == 12
                assert [(fl.name, fl.offset, fl.type) for fl in msg.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
                assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == t * DT_NS
                assert msg.pose.orientation.w == 1.0
                xyz = np.frombuffer(msg.data, dtype="<f4").reshape(-1, 3)
                np.testing.assert_array_equal(xyz, points(e, t))
            elif channel.topic == "/agent_pos":
                np.testing.assert_array_equal(np.array(msg.data, dtype=np.float32), agent_pos(e, t))
            elif channel.topic == "/action":
                np.testing.assert_array_equal(np.array(msg.data, dtype=np.float32), action(e, t))
            elif channel.topic == "/reward":
                assert msg.data == 0.5 * t
            else:
                assert msg.data == success(e, t)
    assert seen == {(topic, e): length(e) for topic in TOPICS for e in range(EPISODES)}


def test_reading_one_topic_uses_the_index(sample):
    with open(sample, "rb") as f:
        reader = make_reader(f)
        msgs = list(reader.iter_messages(topics=["/reward"]))
    assert len(msgs) == sum(length(e) for e in range(EPISODES))
    assert all(ch.topic == "/reward" for _, ch, _ in msgs)


def test_inspect_of_a_bad_file_fails(tmp_path, capfd):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\nnot really")
    assert afro.run(["afro", "data", "inspect", str(bad)]) == 1
    assert "is truncated" in capfd.readouterr().err
