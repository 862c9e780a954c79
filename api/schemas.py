"""Request and response models of the HTTP API (the OpenAPI document at /docs is built from them)."""
from __future__ import annotations

from typing import Any, Literal

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic.json_schema import SkipJsonSchema

from mrr_hil.service.door_task import OpenDoorRecord
from mrr_hil.door.sequence import OpenDoorRequest
from mrr_hil.control.friction_identification import FrictionSweepConfig

__all__ = ["OpenDoorRequest", "ErrorBody", "FieldError", "ValidationErrorBody", "TaskView", "TaskList", "JointView",
           "JointModeBody", "EstopBody", "EstopState", "EstopResult", "OPEN_DOOR_EXAMPLES", "ERROR", "NOT_READY",
           "INVALID", "invalid_or", "IdentifyFrictionRequest", "JointFriction", "FrictionView",
           "IDENTIFY_FRICTION_EXAMPLES"]


class ErrorBody(BaseModel):
    """Every error: what went wrong and what to do about it (api/errors.py writes them)."""

    error: str = Field(description="short, stable description of the error")
    detail: str = Field(description="what exactly, and what to do")
    task_id: str | None = Field(None, description="the task the error is about, where there is one (409: the "
                                "running task)")

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [
        {"error": "a motion task is already running",
         "detail": "task 3f2a9c01d4e7 (open-door) is running (phase pull); wait for it to finish or cancel it "
                   "with POST /tasks/3f2a9c01d4e7/cancel", "task_id": "3f2a9c01d4e7"}]})


class FieldError(BaseModel):
    """One field of a request that does not match its schema."""

    field: str = Field(description="where: the body's field, dotted (`knob_position.0`), `(body)` for the body "
                       "as a whole, or the parameter (`query.limit`, `path.joint_id`)")
    message: str = Field(description="what is wrong with it")
    type: str = Field(description="pydantic's error type (`missing`, `extra_forbidden`, `json_invalid`, ...)")
    input: Any = Field(None, description="the value refused (absent when the body is not JSON at all)")


class ValidationErrorBody(BaseModel):
    """422: the request does not match its schema (in place of FastAPI's HTTPValidationError)."""

    error: str = Field(description="`invalid request`")
    detail: list[FieldError] = Field(description="one entry per bad field")
    hint: str

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [
        {"error": "invalid request", "detail": [{"field": "side", "message": "Input should be 'left' or 'right'",
                                                 "type": "literal_error", "input": "up"}],
         "hint": "see the request schema at /docs; unknown fields are rejected"}]})


# `responses=` entries of the routes.  401/403 are not among them: api/openapi.py declares them (and
# the route's security) from the route's access rule (api/auth.py).
ERROR = {"model": ErrorBody}
NOT_READY = {"model": ErrorBody, "description": "the service is starting, stopping or rebuilding the emulated "
                                                "robot: retry in a moment"}
INVALID = {"model": ValidationErrorBody, "description": "the request does not match its schema"}


def invalid_or(what: str) -> dict[str, Any]:
    """422 for a route that also refuses, with an ErrorBody, a request that is well-formed (`what`)."""
    return {"model": ValidationErrorBody | ErrorBody,
            "description": f"the request does not match its schema (ValidationErrorBody), or {what} (ErrorBody)"}


# The record's fields are declared in mrr_hil/service/task_model.py and, the open-door task's own, mrr_hil/service/door_task.py.
class TaskView(OpenDoorRecord):
    """A task and its record."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "id": "3f2a9c01d4e7", "kind": "open-door", "status": "running", "phase": "pull", "progress": 0.62,
        "door_angle_deg": 41.3, "url": "/tasks/3f2a9c01d4e7",
        "estimate": {"radius_m": 0.78, "base_x_m": 0.41, "base_y_m": -0.66, "knob_height_m": 0.95},
        "errors": [], "created_at": 1765590000.1, "started_at": 1765590000.1, "finished_at": None}]})

    # the record store's alone (TaskRecord.PRIVATE_FIELDS): neither in the schema nor in a body
    request_hash: SkipJsonSchema[str | None] = Field(None, exclude=True)
    recording_url: str | None = Field(None, description="the task's MCAP recording (Foxglove), once it has one")
    url: str


class TaskList(BaseModel):
    tasks: list[TaskView]
    active: str | None = Field(None, description="id of the running task, if any")


class JointView(BaseModel):
    model_config = ConfigDict(extra="allow")

    id: int
    name: str
    mode: str = Field(description="the mode the module acknowledged (host's view): DISABLED, PASSIVE, ACTIVE, "
                      "POST_ACTIVE, BRAKED, FAULT, ESTOPPED")
    position_rad: float | None
    velocity_rad_s: float | None
    torque_nm: float | None
    limit_switches: dict[str, bool | None]
    faults: list[str]
    liveness: dict[str, Any]


class JointModeBody(BaseModel):
    """A joint's new working mode (only while no task runs)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"mode": "POST_ACTIVE"}]})

    mode: Literal["DISABLED", "BRAKED", "POST_ACTIVE", "PASSIVE", "ACTIVE"] = Field(
        description="POST_ACTIVE holds the angle; PASSIVE turns freely (friction cancelled); ACTIVE follows the "
                    "host's trajectory; BRAKED/DISABLED: brake on, amplifier off.  Joints are released "
                    "(ACTIVE/PASSIVE) only from POST_ACTIVE")


class EstopBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    reason: str = Field("operator", max_length=200, description="recorded with the e-stop and the aborted task")


class EstopState(BaseModel):
    model_config = ConfigDict(extra="allow")

    estop: bool


class EstopResult(EstopState):
    """What POST /estop did, and how fast the stop reached the bus."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "estop": True, "reason": "person in the doorway", "aborted_task": "3f2a9c01d4e7", "frame_sent": True,
        "sent_at": 1765590012.4182, "sent_monotonic": 5123.0191, "arrival": "socket read",
        "bus_latency_ms": 0.41, "sent_in": "http parser"}]})

    reason: str = Field(description="recorded with the e-stop and the aborted task")
    aborted_task: str | None = Field(None, description="id of the task the e-stop failed, if one ran")
    frame_sent: bool = Field(description="the bus accepted the ESTOP frame (false: the send failed; the host "
                             "latched anyway)")
    sent_at: float | None = Field(description="Unix time (s) when the bus' send of the ESTOP frame returned")
    sent_monotonic: float | None = Field(description="the same moment on CLOCK_MONOTONIC (s; Python's "
                                         "time.monotonic(), shared by every process on the host)")
    arrival: Literal["socket read", "asgi call"] | None = Field(
        description="which moment bus_latency_ms counts from: the server process reading the request from its "
                    "socket, or (under a server that does not stamp it) the start of the ASGI call")
    bus_latency_ms: float | None = Field(description="from the request's arrival to the ESTOP frame handed to "
                                         "the bus, ms")
    sent_in: Literal["http parser", "asgi"] = Field(
        description="where the frame was sent from: the HTTP server's parser, as soon as the request's head was "
                    "read, or the ASGI call")


class IdentifyFrictionRequest(FrictionSweepConfig):
    """How POST /tasks/identify-friction sweeps the joints; every field has a default (`{}`: J1, J4, J5)."""


class JointFriction(BaseModel):
    """One joint's eq. 2 parameters as the control loop's laws use them now."""

    model_config = ConfigDict(extra="allow")

    name: str
    source: Literal["model", "identified"] = Field(description="identified on the robot, or the robot "
                                                   "description's (robot.toml)")
    viscous: float = Field(description="B = b_m gamma, joint side (N m s/rad)")
    b_m: float = Field(description="B / gamma, motor side (N m s/rad)")
    f_c: float = Field(description="Coulomb friction (N m)")
    f_s: float = Field(description="static excess, the Stribeck term's height (N m)")
    f_tau: float = Field(description="Stribeck rate (s^2/rad^2)")
    std: dict[str, float | None] | None = Field(None, description="identified: 1-sigma std of each parameter")
    rms_nm: float | None = Field(None, description="identified: RMS residual of the fit (N m)")
    n_points: int | None = Field(None, description="identified: (velocity, torque) points fitted")
    model: dict[str, float] = Field(description="the robot description's values, for comparison")


class FrictionView(BaseModel):
    """The joint friction (paper eq. 2) the host compensates now: the active law's nominal model and the
    passive joints' feed-forward (eq. 32)."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "source": "identified", "identified_at": 1765590000.1, "task_id": "3f2a9c01d4e7", "stored": True,
        "note": None, "joints": [{"name": "J1", "source": "identified", "viscous": 0.336, "b_m": 0.0028,
                                  "f_c": 0.840, "f_s": 0.556, "f_tau": 39.3, "rms_nm": 0.0013, "n_points": 12,
                                  "std": {"viscous": 0.0098, "f_c": 0.0043, "f_s": 0.0039, "f_tau": 0.37},
                                  "model": {"viscous": 0.48, "f_c": 1.2, "f_s": 0.8, "f_tau": 40.0}}]}]})

    source: Literal["model", "identified"] = Field(description="identified: at least one joint's parameters come "
                                                   "from an identification")
    identified_at: float | None = Field(None, description="Unix time of the identification in force")
    task_id: str | None = Field(None, description="the task that identified it")
    restored_at: float | None = Field(None, description="Unix time it was read back from the data directory at a "
                                      "start (absent: identified by this process)")
    context: dict[str, Any] | None = Field(None, description="what it was identified on: robot description, "
                                           "simulator scenario")
    joints: list[JointFriction]
    stored: bool = Field(description="an identification is stored in the data directory (friction.json)")
    note: str | None = Field(None, description="why a stored identification is not in force, where it is not")


IDENTIFY_FRICTION_EXAMPLES = {
    "default": {"summary": "J1, J4 and J5, the default sweep (~30 s of robot time)", "value": {}},
    "one joint, fewer speeds": {"summary": "J1 only, five speeds",
                                "value": {"joints": ["J1"], "speeds_rad_s": [0.03, 0.08, 0.15, 0.3, 0.5]}},
}


OPEN_DOOR_EXAMPLES = {
    "default": {"summary": "open the door as configured", "value": {}},
    "70 degrees, slower": {"summary": "open to 70 degrees with a slower base",
                           "value": {"target_angle_deg": 70, "max_speed": 0.1}},
    "right-hinged door": {"summary": "a door hinged on the robot's right (the scenario's door must be)",
                          "value": {"side": "right"}},
    "all-active baseline": {"summary": "every joint position-controlled (the paper's comparison)",
                            "value": {"strategy": "all-active", "planner": "ellipse"}},
    "hinge error": {"summary": "test robustness: the host believes the hinge 50 mm off",
                    "value": {"hinge_error_mm": 50}},
    "identify the friction first": {"summary": "sweep J1, J4, J5 and compensate their identified friction",
                                    "value": {"identify_friction": True}},
}


async def read_json_body(request: Request, model: type[BaseModel]) -> BaseModel:
    """The request's body validated strictly as `model`, whatever its Content-Type (curl -d sends
    form-encoded by default); an empty body is `{}`.  Validation errors answer 422 like FastAPI's."""
    raw = await request.body()
    try:
        return model.model_validate_json(raw if raw.strip() else b"{}", strict=True)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors(include_url=False))
