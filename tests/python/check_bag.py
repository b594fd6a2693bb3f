"""Opens a ridematch bag with three independent readers and decodes every message.

usage: check_bag.py BAG_DIR [--truncated]

A bag may hold several files (<name>_0.mcap, <name>_1.mcap… when a restarted recorder continued
it): the MCAP reader reads each, rosbags the bag as one.

Prints JSON: per reader, messages decoded per topic, and under "jazzy" what a ROS 2 Jazzy tool
sees: metadata version and distro, per topic the RIHS01 hash the bag carries (metadata.yaml and
channel metadata) next to the one rosbags computes from the bag's own schema and the one of
rosbags' Jazzy type store (standard types), the rosbag2 metadata record, and the log-time span.
--truncated: the recorder was killed, so only a linear MCAP read (up to the last complete chunk)
is expected to work; the others are skipped.
"""
import json
import sys
from pathlib import Path


def with_mcap(mcap_path, truncated):
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Schema, Message
    from mcap_ros2.decoder import DecoderFactory

    counts = {}
    if truncated:
        # Linear read with decoding by hand: schemas/channels as they come, stop at the cut.
        from mcap_ros2._dynamic import generate_dynamic

        schemas, channels, decoders = {}, {}, {}
        with open(mcap_path, "rb") as f:
            try:
                for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = channels[rec.channel_id]
                        if ch.id not in decoders:
                            s = schemas[ch.schema_id]
                            decoders[ch.id] = generate_dynamic(s.name, s.data.decode())[s.name]
                        decoders[ch.id](rec.data)
                        counts[ch.topic] = counts.get(ch.topic, 0) + 1
            except Exception as e:  # the cut-off tail
                counts["_stopped_by"] = type(e).__name__
        return counts
    with open(mcap_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2", header.profile
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert "offered_qos_profiles" in channel.metadata
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "no chunk indexes"
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        assert all(ci.message_index_length > 0 for ci in summary.chunk_indexes), "missing message indexes"
    return counts


def with_rosbags(bag_dir):
    from rosbags.highlevel import AnyReader

    counts = {}
    with AnyReader([Path(bag_dir)]) as reader:
        for conn, _t, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def jazzy_view(bag_dir, mcap_path):
    """What Jazzy-era rosbag2 readers rely on, checked with rosbags' own type hashing."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg
    from ruamel.yaml import YAML

    out = {"topics": {}}
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    meta = YAML(typ="safe").load((Path(bag_dir) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    out["version"] = meta["version"]
    out["custom_data"] = meta.get("custom_data")
    with Reader(Path(bag_dir)) as reader:
        out["ros_distro"] = reader.ros_distro
        for conn in reader.connections:
            out["topics"][conn.topic] = {"type": conn.msgtype, "metadata_hash": conn.digest}
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            # A fresh store with only the bag's own definitions: the hash comes from the schema text.
            own = get_typestore(Stores.EMPTY)
            own.register(get_types_from_msg(schema.data.decode(), schema.name))
            entry = out["topics"].setdefault(ch.topic, {})
            entry["channel_hash"] = ch.metadata.get("topic_type_hash")
            entry["rosbags_hash"] = own.hash_rihs01(schema.name)
            if schema.name in jazzy.fielddefs:
                entry["jazzy_store_hash"] = jazzy.hash_rihs01(schema.name)
        out["log_time_ns"] = [summary.statistics.message_start_time, summary.statistics.message_end_time]
        out["metadata_records"] = {m.name: sorted(m.metadata) for m in reader.iter_metadata()}
    return out


def main():
    bag = Path(sys.argv[1])
    truncated = "--truncated" in sys.argv
    mcaps = sorted(bag.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert mcaps, f"no .mcap in {bag}"
    counts = {}
    for m in mcaps:
        for topic, n in with_mcap(m, truncated).items():
            counts[topic] = n if topic == "_stopped_by" else counts.get(topic, 0) + n
    out = {"mcap": counts, "files": [m.name for m in mcaps]}
    if not truncated:
        out["rosbags"] = with_rosbags(bag)
        # The last file carries the rosbag2 metadata record of the whole bag.
        out["jazzy"] = jazzy_view(bag, mcaps[-1])
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
