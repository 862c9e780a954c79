"""Reading a task's MCAP file back with the `mcap` reader, and the checks every recording must pass."""
from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from mrr_hil.foxglove_channels import TOPICS


def _protobuf_class(schema):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_mcap(path: Path | str, raw: frozenset[str] = frozenset()) -> dict[str, Any]:
    """{"messages": {topic: [decoded, ...]}, "schemas": {topic: (name, encoding)}, "metadata": {topic: {...}},
    "log_times": {topic: [ns, ...]}} of a file (JSON decoded to dicts, protobuf to messages; the topics in
    `raw` left as bytes: decoding 200 000 CAN frames costs seconds)."""
    out: dict[str, Any] = {"messages": defaultdict(list), "schemas": {}, "metadata": {}, "log_times": defaultdict(list)}
    classes: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            out["schemas"][topic] = (schema.name if schema else None, schema.encoding if schema else None)
            out["metadata"][topic] = dict(channel.metadata)
            if topic in raw:
                value = message.data
            elif channel.message_encoding == "json":
                value = json.loads(message.data)
            elif channel.message_encoding == "protobuf":
                if schema.id not in classes:
                    classes[schema.id] = _protobuf_class(schema)
                value = classes[schema.id].FromString(message.data)
            else:
                raise AssertionError(f"{topic}: unexpected encoding {channel.message_encoding}")
            out["messages"][topic].append(value)
            out["log_times"][topic].append(message.log_time)
    return out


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


def asc_counts(path: Path | str) -> tuple[int, int]:
    """(frames, SYNC frames) of a python-can ASC log, by a plain scan of its lines (can.LogReader takes
    ~40 us a line: 8 s for an opening).  tests/test_mcap_recording.py checks the scan against it."""
    n = syncs = 0
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            p = line.split(None, 4)
            if len(p) > 3 and p[3] in ("Rx", "Tx"):
                n += 1
                syncs += p[2] == "1"
    return n, syncs


def check_task_recording(path: Path | str, can_log: Path | str | None, telemetry_file: Path | str | None,
                         expect_estimate: bool) -> dict[str, Any]:
    """Every channel is there with the schema Foxglove knows, and the counts equal what the task's other
    records hold: one joint-state message per SYNC frame of the CAN log, one CAN message per frame, one
    telemetry message per JSONL line.  Returns what read_mcap read."""
    rec = read_mcap(path, raw=frozenset({"/can/frames"}))
    msgs = rec["messages"]
    wanted = set(TOPICS) - (set() if expect_estimate else {"/estimate"})
    assert wanted <= set(msgs), f"missing channels: {sorted(wanted - set(msgs))}"
    assert rec["schemas"]["/task/log"] == ("foxglove.Log", "protobuf")
    assert rec["schemas"]["/base/odometry"] == ("foxglove.PoseInFrame", "protobuf")
    assert rec["schemas"]["/joint_states"] == ("mrr_hil.JointStates", "jsonschema")
    assert rec["metadata"]["/truth/grasp_wrench"]["ground_truth"] == "true"

    frames = msgs["/can/frames"]
    kinds = Counter(json.loads(m)["name"] for m in frames[::50])       # a sample: every 50th frame
    assert kinds["BROADCAST.SYNC"] > 0 and kinds["J1.FEEDBACK"] > 0 and kinds["J5.COMMAND"] > 0
    assert len(msgs["/joint_states"]) == sum(1 for m in frames if b'"name":"BROADCAST.SYNC"' in m)
    assert len(msgs["/base/odometry"]) == sum(1 for m in frames if b'"name":"BASE.ODOMETRY"' in m) > 0
    assert len(msgs["/base/command"]) == sum(1 for m in frames if b'"name":"BASE.COMMAND"' in m) > 0
    if can_log is not None:
        n, syncs = asc_counts(can_log)
        assert len(frames) == n
        assert syncs > 0 and len(msgs["/joint_states"]) == syncs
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
