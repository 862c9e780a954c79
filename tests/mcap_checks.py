"""Reading a task's MCAP file back with the `mcap` reader, and the checks every recording must pass."""
from __future__ import annotations

import itertools
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from firmware_interface.protocol import arbitration_id, default_protocol
from mrr_hil.recording.foxglove_channels import TOPICS


def _protobuf_class(schema):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_mcap(path: Path | str, skip: frozenset[str] = frozenset()) -> dict[str, Any]:
    """{"messages": {topic: [decoded, ...]}, "counts": {topic: n}, "schemas": {topic: (name, encoding)},
    "metadata": {topic: {...}}, "log_times": {topic: [ns, ...]}} of a file: JSON decoded to dicts,
    protobuf to messages.  Without `skip`, every message through the mcap reader; the topics in `skip`
    are only counted (from the file's summary) and the others read by `scan_chunks`: the mcap reader
    parses every record in Python, 10-20 s for an opening's 200 000 CAN frames."""
    out: dict[str, Any] = {"messages": defaultdict(list), "counts": {}, "schemas": {}, "metadata": {},
                           "log_times": defaultdict(list)}
    classes: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            out["schemas"][ch.topic] = (schema.name if schema else None, schema.encoding if schema else None)
            out["metadata"][ch.topic] = dict(ch.metadata)
            out["counts"][ch.topic] = summary.statistics.channel_message_counts.get(cid, 0)
        wanted = {cid: ch for cid, ch in summary.channels.items() if ch.topic not in skip}
        if skip:
            f.seek(0)
            messages = ((summary.schemas.get(wanted[cid].schema_id), wanted[cid], t, data)
                        for cid, t, data in scan_chunks(f.read(), summary.chunk_indexes, set(wanted)))
        else:
            messages = ((schema, channel, m.log_time, m.data)
                        for schema, channel, m in reader.iter_messages(log_time_order=False))
        for schema, channel, log_time, data in messages:
            topic = channel.topic
            if channel.message_encoding == "json":
                value = json.loads(data)
            elif channel.message_encoding == "protobuf":
                if schema.id not in classes:
                    classes[schema.id] = _protobuf_class(schema)
                value = classes[schema.id].FromString(data)
            else:
                raise AssertionError(f"{topic}: unexpected encoding {channel.message_encoding}")
            out["messages"][topic].append(value)
            out["log_times"][topic].append(log_time)
    for ch in wanted.values():
        assert len(out["messages"][ch.topic]) == out["counts"][ch.topic], ch.topic   # the summary is right
    return out


def scan_chunks(buf: bytes, chunk_indexes, channel_ids: set[int]):
    """(channel id, log time, data) of the Message records of `channel_ids` in the chunks that the
    summary's chunk indexes point at, by the MCAP spec's record layouts, skipping the others unparsed."""
    import struct

    import lz4.frame
    import zstandard
    u8, u16, u32, u64 = (struct.Struct(f).unpack_from for f in ("<B", "<H", "<I", "<Q"))
    for ci in chunk_indexes:
        off = ci.chunk_start_offset + 9 + 16          # opcode, record length; message start and end times
        (size,), off = u64(buf, off), off + 8 + 4     # uncompressed size; its CRC
        (n,) = u32(buf, off)
        compression, off = buf[off + 4:off + 4 + n], off + 4 + n
        (n,) = u64(buf, off)
        records = buf[off + 8:off + 8 + n]
        if compression == b"zstd":
            data = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
        elif compression == b"lz4":
            data = lz4.frame.decompress(records)
        elif compression == b"":
            data = records
        else:
            raise AssertionError(f"unknown chunk compression {compression!r}")
        p, end = 0, len(data)
        while p < end:
            (op,), (length,) = u8(data, p), u64(data, p + 1)
            body = p + 9
            if op == 0x05:                              # Message: channel id, sequence, log time, publish time
                (cid,) = u16(data, body)
                if cid in channel_ids:
                    yield cid, u64(data, body + 6)[0], data[body + 22:body + length]
            p = body + length


def can_frames_sample(path: Path | str, n: int = 2000) -> list[dict[str, Any]]:
    """The first `n` /can/frames messages of a file, decoded."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        f.seek(0)
        cid = next(c for c, ch in summary.channels.items() if ch.topic == "/can/frames")
        it = scan_chunks(f.read(), summary.chunk_indexes, {cid})
        return [json.loads(data) for _, _, data in itertools.islice(it, n)]


def wait_for_recording(client, task_id: str, timeout: float = 60.0):
    """GET /tasks/{id}/recording.mcap once it is written (409 while the task runs and while the file is
    built after it); returns the 200 response."""
    import time
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/tasks/{task_id}/recording.mcap")
        if r.status_code != 409 or time.monotonic() > deadline:
            return r
        time.sleep(0.2)


def asc_counts(path: Path | str) -> Counter:
    """Frames per identifier of a python-can ASC log, by a plain scan of its lines (can.LogReader takes
    ~40 us a line: 8 s for an opening).  tests/test_mcap_recording.py checks the scan against it."""
    ids: Counter = Counter()
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            p = line.split(None, 4)
            if len(p) > 3 and p[3] in ("Rx", "Tx"):
                ids[int(p[2], 16)] += 1
    return ids


_P = default_protocol()
SYNC_ID = arbitration_id(0, _P.broadcast["SYNC"].cmd)
ODOMETRY_ID = arbitration_id(8, _P.base["ODOMETRY"].cmd)        # the base's default node id (robot.toml)
BASE_COMMAND_ID = arbitration_id(8, _P.base["COMMAND"].cmd)


def check_task_recording(path: Path | str, can_log: Path | str | None, telemetry_file: Path | str | None,
                         expect_estimate: bool) -> dict[str, Any]:
    """Every channel is there with the schema Foxglove knows, and the counts equal what the task's other
    records hold: one joint-state message per SYNC frame of the CAN log, one CAN message per frame, one
    telemetry message per JSONL line.  Returns what read_mcap read."""
    rec = read_mcap(path, skip=frozenset({"/can/frames"}))
    msgs, counts = rec["messages"], rec["counts"]
    wanted = set(TOPICS) - (set() if expect_estimate else {"/estimate"})
    assert wanted <= {t for t, n in counts.items() if n > 0}, f"missing channels: {sorted(wanted - set(counts))}"
    assert rec["schemas"]["/task/log"] == ("foxglove.Log", "protobuf")
    assert rec["schemas"]["/base/odometry"] == ("foxglove.PoseInFrame", "protobuf")
    assert rec["schemas"]["/joint_states"] == ("mrr_hil.JointStates", "jsonschema")
    assert rec["metadata"]["/truth/grasp_wrench"]["ground_truth"] == "true"

    kinds = Counter(m["name"] for m in can_frames_sample(path))
    assert kinds["BROADCAST.SYNC"] > 0 and kinds["J1.FEEDBACK"] > 0 and kinds["J5.COMMAND"] > 0
    if can_log is not None:
        ids = asc_counts(can_log)
        assert counts["/can/frames"] == sum(ids.values())
        assert counts["/joint_states"] == ids[SYNC_ID] > 0
        assert counts["/base/odometry"] == ids[ODOMETRY_ID] > 0
        assert counts["/base/command"] == ids[BASE_COMMAND_ID] > 0
    if telemetry_file is not None:
        lines = Path(telemetry_file).read_text().splitlines()
        assert len(msgs["/telemetry"]) == len(lines) > 0
        assert msgs["/telemetry"][-1] == json.loads(lines[-1])

    # Joint states carry the five joints, their cycle counters increase (the SYNC counter wraps).
    js = msgs["/joint_states"]
    assert all(len(m["position"]) == len(m["effort_command"]) == len(m["mode_ack"]) == 5 for m in js)
    late = js[len(js) // 2]
    assert all(isinstance(x, float) for x in late["position"] + late["velocity"] + late["effort"])
    assert all(late["mode_ack"]) and all(late["mode_command"])
    # Phases are log lines, in the order the task went through them; the last says how it ended.
    logs = [m.message for m in msgs["/task/log"]]
    assert logs[0].startswith("phase ") and logs[-1].startswith("task ")
    assert msgs["/task/progress"] and all(0.0 <= m["progress"] <= 1.0 for m in msgs["/task/progress"])
    if expect_estimate:
        assert {"radius_m", "knob_height_m"} <= set(msgs["/estimate"][-1])
    w = msgs["/truth/grasp_wrench"]
    assert all(set(m) >= {"radial_n", "vertical_n", "tangential_n"} for m in w)
    for topic, times in rec["log_times"].items():
        assert all(t > 1.5e18 for t in times), topic          # wall-clock ns, not loop time
    return rec
