"""Reading a task's MCAP file back with the `mcap` reader, and the checks every recording must pass."""
from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import can
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from mrr_hil.foxglove_channels import TOPICS


def _protobuf_class(schema):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_mcap(path: Path | str) -> dict[str, Any]:
    """{"messages": {topic: [decoded, ...]}, "schemas": {topic: (name, encoding)}, "metadata": {topic: {...}},
    "log_times": {topic: [ns, ...]}} of a file (JSON decoded to dicts, protobuf to messages)."""
    out: dict[str, Any] = {"messages": defaultdict(list), "schemas": {}, "metadata": {}, "log_times": defaultdict(list)}
    classes: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            out["schemas"][topic] = (schema.name if schema else None, schema.encoding if schema else None)
            out["metadata"][topic] = dict(channel.metadata)
            if channel.message_encoding == "json":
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


def check_task_recording(path: Path | str, can_log: Path | str | None, telemetry_file: Path | str | None,
                         expect_estimate: bool) -> dict[str, Any]:
    """Every channel is there with the schema Foxglove knows, and the counts equal what the task's other
    records hold: one joint-state message per SYNC frame of the CAN log, one CAN message per frame, one
    telemetry message per JSONL line.  Returns what read_mcap read."""
    rec = read_mcap(path)
    msgs = rec["messages"]
    wanted = set(TOPICS) - (set() if expect_estimate else {"/estimate"})
    assert wanted <= set(msgs), f"missing channels: {sorted(wanted - set(msgs))}"
    assert rec["schemas"]["/task/log"] == ("foxglove.Log", "protobuf")
    assert rec["schemas"]["/base/odometry"] == ("foxglove.PoseInFrame", "protobuf")
    assert rec["schemas"]["/joint_states"] == ("mrr_hil.JointStates", "jsonschema")
    assert rec["metadata"]["/truth/grasp_wrench"]["ground_truth"] == "true"

    if can_log is not None:
        frames = list(can.LogReader(str(can_log)))
        assert len(msgs["/can/frames"]) == len(frames)
        syncs = sum(1 for m in frames if m.arbitration_id == 0x001)
        assert syncs > 0 and len(msgs["/joint_states"]) == syncs
        kinds = Counter(m["name"] for m in msgs["/can/frames"])
        assert kinds["BROADCAST.SYNC"] == syncs and kinds["J1.FEEDBACK"] > 0 and kinds["J5.COMMAND"] > 0
        assert len(msgs["/base/odometry"]) == kinds["BASE.ODOMETRY"] > 0
        assert len(msgs["/base/command"]) == kinds["BASE.COMMAND"] > 0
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
