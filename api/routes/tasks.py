"""Motion tasks: start an opening, list, poll, cancel."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.responses import FileResponse

from api.auth import read_access, require_token
from api.errors import ApiError
from api.responses import fast_json
from mrr_hil.recording.mcap_recording import is_building
from mrr_hil.service.records import MCAP_NAME
from api.schemas import (read_json_body, ERROR, NOT_READY, OPEN_DOOR_EXAMPLES, OpenDoorRequest, TaskList, TaskView,
                         invalid_or)

router = APIRouter(tags=["tasks"])

_BODY_SCHEMA = OpenDoorRequest.model_json_schema()


@router.post(
    "/tasks/open-door", status_code=202, response_model=TaskView,
    dependencies=[Depends(require_token)],
    summary="Open the door (starts a task)",
    description=(
        "Starts the open-door task (paper section III.C): grasp and turn the knob, estimate the door, set J2, "
        "pull the door open with J1, J4, J5 passive.  Every field has a default: `{}` (or no body) opens the "
        "door as configured.  Answers 202 with the task; poll its URL (also in `Location`).  One motion task at "
        "a time: 409 names the running one.  With an `Idempotency-Key` header a retried POST returns the same "
        "task (header `Idempotent-Replayed: true`); the same key with a different body is refused (422).  "
        "Types are checked strictly: `\"90\"` is not a number."),
    responses={409: ERROR, 422: invalid_or("the Idempotency-Key was used for another body"), 503: NOT_READY},
    openapi_extra={"requestBody": {"required": False, "content": {"application/json": {
        "schema": _BODY_SCHEMA, "examples": OPEN_DOOR_EXAMPLES}}}},
)
async def open_door(request: Request, response: Response,
                    idempotency_key: str | None = Header(None, max_length=200, description=(
                        "makes retries safe: the same key and body return the same task"))):
    body = await read_json_body(request, OpenDoorRequest)
    svc = request.app.state.service
    task, created = svc.submit_open_door(body.model_dump(mode="json"), idempotency_key)
    response.headers["Location"] = task["url"]
    if not created:
        response.headers["Idempotent-Replayed"] = "true"
    return task


@router.get("/tasks", response_model=TaskList, dependencies=[Depends(read_access)], summary="List tasks (newest first)")
async def list_tasks(request: Request,
                     status: str | None = Query(None, pattern="^(queued|running|succeeded|failed|cancelled|interrupted)$",
                                                description="only tasks in this status"),
                     limit: int = Query(50, ge=1, le=1000)):
    svc = request.app.state.service
    a = svc.tasks.active
    return fast_json({"tasks": svc.tasks.list(limit, status), "active": None if a is None else a.id})


@router.get("/tasks/{task_id}", response_model=TaskView, dependencies=[Depends(read_access)],
            summary="A task: status, phase, progress, door angle, estimate, errors, timestamps",
            responses={404: ERROR, 405: ERROR})
async def get_task(request: Request, task_id: str):
    if task_id in ("open-door", "identify-friction"):
        raise ApiError(405, "method not allowed", f"POST /tasks/{task_id} starts that task; GET /tasks lists the "
                                                  "tasks, GET /tasks/{id} shows one")
    return fast_json(request.app.state.service.tasks.get(task_id))


@router.get("/tasks/{task_id}/recording.mcap", dependencies=[Depends(read_access)], response_class=FileResponse,
            summary="The task's MCAP recording (open it in Foxglove)",
            description="Joint states every control cycle, base odometry and command, phases as log messages, the "
                        "estimate, the grasp wrench (simulator ground truth), every CAN frame.  404 if the task "
                        "has none (recorded with record_mcap off, or before MCAP recording existed); 409 while the "
                        "task runs and for the few seconds after it while the file is written.",
            responses={200: {"content": {"application/octet-stream": {}}}, 404: ERROR, 409: ERROR})
async def task_recording(request: Request, task_id: str):
    svc = request.app.state.service
    task = svc.tasks.get(task_id)          # 404 for an unknown task
    if task["status"] in ("queued", "running"):
        raise ApiError(409, "still recording", f"task {task_id} is {task['status']}; its recording is finished "
                                               "when the task ends")
    path = svc.store.tasks_dir / task_id / MCAP_NAME
    if not path.is_file() and is_building(path):
        raise ApiError(409, "still recording", f"task {task_id}'s recording is being written (a few seconds after "
                                               "the task's end); retry", headers={"Retry-After": "2"})
    if not path.is_file():
        raise ApiError(404, "no recording", f"task {task_id} has no MCAP recording (record_mcap was off, the "
                                            "service stopped before it was written, or an older version recorded "
                                            f"the task); its CAN log is {task.get('can_log')}")
    return FileResponse(path, media_type="application/octet-stream", filename=f"mrr-hil-{task_id}.mcap")


@router.post("/tasks/{task_id}/cancel", status_code=202, response_model=TaskView,
             dependencies=[Depends(require_token)], responses={404: ERROR, 409: ERROR},
             summary="Cancel a task",
             description="Asks the running task to stop: the base stops and every joint holds; the task then "
                         "ends `cancelled` (poll it).  409 if it has already finished.  For an emergency use "
                         "POST /estop instead.")
async def cancel_task(request: Request, task_id: str):
    return request.app.state.service.tasks.cancel(task_id)
