"""The service's settings: command line > environment (MRR_HIL_*) > config file (TOML) > defaults.

    MRR_HIL_BUS=socketcan MRR_HIL_CHANNEL=vcan0 MRR_HIL_SIM=none mrr-hil serve
    mrr-hil serve --config /etc/mrr-hil.toml          # or MRR_HIL_CONFIG=/etc/mrr-hil.toml

A config file holds the same names as the fields below, lower case, e.g.

    bus = "socketcan"
    channel = "vcan0"
    sim = "none"
    port = 8080
    data_dir = "/var/lib/mrr-hil"
"""
from __future__ import annotations

import contextvars
import os
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict, TomlConfigSettingsSource

from firmware_interface.bus import BusConfig
from mrr_hil.system import SimMode, SystemSettings

_CONFIG_FILE: contextvars.ContextVar[Path | None] = contextvars.ContextVar("mrr_hil_config_file", default=None)


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "mrr-hil"


class ServiceSettings(BaseSettings):
    """Everything `mrr-hil serve` needs; every field has a default."""

    model_config = SettingsConfigDict(env_prefix="MRR_HIL_", extra="forbid", case_sensitive=False)

    # The bus and the robot
    bus: str = Field("virtual", description="python-can interface: virtual (in-process), socketcan, ...")
    channel: str = Field("mrr-hil", description="CAN channel: vcan0, can0, or the virtual bus' name")
    fd: bool = Field(False, description="CAN FD frames")
    bitrate: int = Field(1_000_000, description="nominal bitrate, bit/s (for the load model; socketcan's is the kernel's)")
    sim: SimMode = Field(SimMode.REALTIME, description="realtime: emulated robot paced by the wall clock; "
                         "lockstep: emulated robot one period per cycle (tests); none: a real robot or `mrr-hil sim` "
                         "elsewhere on the bus")
    scenario: Path | None = Field(None, description="scenario TOML of the emulated robot (door, hinge, knob)")
    robot: Path | None = Field(None, description="robot description TOML (default: the packaged one)")
    rate_hz: float = Field(500.0, ge=10, le=4000, description="control rate, Hz")
    realtime_priority: int | None = Field(50, ge=11, le=98, description="SCHED_FIFO priority of the control loop's "
                                          "thread where permitted (root or CAP_SYS_NICE; silently normal "
                                          "scheduling elsewhere); the embedded robot's thread gets 10 less. "
                                          "Keeps the HTTP side from delaying the loop; null: normal scheduling")
    http_realtime_priority: int | None = Field(30, ge=1, le=97, description="SCHED_FIFO priority of the HTTP "
                                               "server's thread (the event loop that answers requests, POST /estop "
                                               "among them) where permitted, while the loop runs real time at its "
                                               "own SCHED_FIFO priority; kept below the embedded robot's "
                                               "(at most realtime_priority - 11).  Without it, other processes on a busy "
                                               "machine delay the e-stop by tens of ms and preempt the thread while "
                                               "it holds the GIL the loop waits for; null: normal scheduling")

    # HTTP
    host: str = Field("127.0.0.1", description="address to bind; 0.0.0.0 exposes the robot to the network")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    data_dir: Path = Field(default_factory=default_data_dir,
                           description="task records (SQLite), CAN logs, telemetry, the generated API token")

    # Live view
    foxglove_port: int | None = Field(None, ge=0, le=65535, description="run the Foxglove WebSocket server on "
                                      "this port (live joint states, base, task, /tf; 0: any free port); "
                                      "off by default")
    foxglove_host: str = Field("127.0.0.1", description="address of the Foxglove server: loopback only (it has "
                               "no authentication)")

    # Security
    api_token: SecretStr | None = Field(None, description="bearer token for every endpoint that moves or changes "
                                        "anything; if neither this nor api_token_file is set, one is generated "
                                        "into <data_dir>/api_token (mode 0600) and printed once")
    api_token_file: Path | None = Field(None, description="file holding the bearer token")
    read_requires_token: bool = Field(False, description="also require the token to read status (GET endpoints)")
    estop_requires_token: bool = Field(False, description="require the token for POST /estop (default: anyone "
                                       "who can reach the service may stop the robot; RESET always needs it)")

    # Records
    can_log_format: Literal["asc", "blf"] = Field("asc", description="per-task CAN log: asc (text, flushed every "
                                                  "0.5 s, readable after a crash) or blf (compact); both replay with "
                                                  "`python -m can.player`")
    telemetry_record_hz: float = Field(20.0, gt=0, le=200, description="joint-state sampling rate of the task's "
                                       "telemetry file (JSONL)")
    record_mcap: bool = Field(True, description="per-task MCAP file (recording.mcap, for Foxglove): joint states "
                              "every cycle, base, phases, estimate, CAN frames; written by the recorder's thread")
    telemetry_max_hz: float = Field(100.0, gt=0, le=500, description="highest rate a /telemetry client may ask for")
    task_timeout_s: float = Field(600.0, gt=0, description="wall-clock limit of one motion task")

    @field_validator("foxglove_host")
    @classmethod
    def _loopback(cls, v: str) -> str:
        from mrr_hil.live_foxglove import check_loopback
        return check_loopback(v)

    @field_validator("bus")
    @classmethod
    def _known_interface(cls, v: str) -> str:
        BusConfig(interface=v)          # the same check and message as the bus factory
        return v

    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
                                   file_secret_settings: PydanticBaseSettingsSource):
        sources = [init_settings, env_settings]
        path = _CONFIG_FILE.get() or (Path(os.environ["MRR_HIL_CONFIG"]) if os.environ.get("MRR_HIL_CONFIG") else None)
        if path is not None:
            if not path.is_file():
                raise FileNotFoundError(f"config file {path} does not exist (from --config or MRR_HIL_CONFIG)")
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=path))
        return tuple(sources)

    @classmethod
    def load(cls, config_file: Path | str | None = None, **overrides: Any) -> "ServiceSettings":
        """Settings from overrides (None values ignored) > env > config_file > defaults."""
        tok = _CONFIG_FILE.set(Path(config_file) if config_file else None)
        try:
            return cls(**{k: v for k, v in overrides.items() if v is not None})
        finally:
            _CONFIG_FILE.reset(tok)

    def system_settings(self) -> SystemSettings:
        return SystemSettings(bus=BusConfig(interface=self.bus, channel=self.channel, fd=self.fd,
                                            bitrate=self.bitrate),
                              sim=self.sim, scenario=self.scenario, robot=self.robot, rate_hz=self.rate_hz,
                              realtime_priority=self.realtime_priority)
