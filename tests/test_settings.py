"""One declaration of the service's settings (mrr_hil/service/settings.py): the command line, the environment, the
config file and SystemSettings all reach the same fields with the same defaults."""
from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path

import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.service.cli import _parser, main
from mrr_hil.service.settings import CLI_EXCLUDED, ServiceSettings, cli_flag, default_text, env_var
from mrr_hil.service.system import SystemSettings

FIELDS = ServiceSettings.model_fields
ON_CLI = [name for name in FIELDS if name not in CLI_EXCLUDED]


@pytest.fixture(autouse=True)
def _no_mrr_hil_env(monkeypatch):
    """The developer's own MRR_HIL_* would otherwise decide what these tests see."""
    for k in [k for k in os.environ if k.startswith("MRR_HIL_")]:
        monkeypatch.delenv(k)


def _serve_args(*argv: str) -> argparse.Namespace:
    return _parser("serve").parse_args(["serve", *argv])


@pytest.mark.parametrize("cmd", ["serve", "run"])
def test_serve_help_lists_every_setting_with_its_default_and_variable(cmd, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")          # one line per option, nothing wrapped
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    # each option's entry: its line and, where the option is long, the help on the next one
    entries = [" ".join(e.split()) for e in re.split(r"\n(?=  -)", capsys.readouterr().out)]
    for name in ON_CLI:
        entry = next((e for e in entries if e.startswith((cli_flag(name) + " ", cli_flag(name) + ","))), None)
        assert entry is not None, f"{cli_flag(name)} ({name}) missing from `{cmd} --help`"
        assert f"[{env_var(name)}]" in entry
        if default_text(FIELDS[name]) is not None:
            assert f"(default: {default_text(FIELDS[name])})" in entry, entry


def test_the_options_people_use_keep_their_names():
    # scripts, the README, docs and tests use these
    assert {cli_flag(n) for n in ON_CLI} >= {"--bus", "--channel", "--fd", "--bitrate", "--sim", "--scenario",
                                             "--robot", "--rate", "--rt-priority", "--http-rt-priority", "--host",
                                             "--port", "--data-dir", "--foxglove-port", "--log-level"}
    assert env_var("rate_hz") == "MRR_HIL_RATE_HZ" and env_var("data_dir") == "MRR_HIL_DATA_DIR"


def test_an_option_not_given_leaves_the_setting_to_the_environment_file_and_default():
    # No argparse default anywhere: one would shadow the environment and the file, and could drift.
    args = _serve_args()
    assert not set(vars(args)) & set(FIELDS)
    assert ServiceSettings.from_args(args).model_dump() == ServiceSettings().model_dump()


@pytest.mark.parametrize("name", [n for n in ON_CLI if default_text(FIELDS[n]) is not None])
def test_each_setting_reads_the_same_from_the_command_line_the_environment_and_the_file(name, tmp_path,
                                                                                        monkeypatch):
    # the default, spelled as the help shows it: each way in must read it back as the default
    text, default = default_text(FIELDS[name]), getattr(ServiceSettings(), name)
    if FIELDS[name].annotation is bool:
        argv = [cli_flag(name) if default else "--no-" + cli_flag(name)[2:]]
    else:
        argv = [cli_flag(name), text]
    assert getattr(ServiceSettings.from_args(_serve_args(*argv)), name) == default
    cfg = tmp_path / "mrr.toml"
    toml_value = text if isinstance(default, (bool, int, float)) else json.dumps(text)    # numbers bare, the rest quoted
    cfg.write_text(f"{name} = {toml_value}\n")
    assert getattr(ServiceSettings.load(cfg), name) == default
    monkeypatch.setenv(env_var(name), text)
    assert getattr(ServiceSettings.load(None), name) == default


def test_command_line_beats_environment_beats_file(tmp_path, monkeypatch):
    cfg = tmp_path / "mrr.toml"
    cfg.write_text('port = 8081\nrecord_mcap = false\nsim = "lockstep"\n')
    monkeypatch.setenv("MRR_HIL_CONFIG", str(cfg))
    assert ServiceSettings.from_args(_serve_args()).port == 8081
    monkeypatch.setenv("MRR_HIL_PORT", "8082")
    monkeypatch.setenv("MRR_HIL_RECORD_MCAP", "false")
    s = ServiceSettings.from_args(_serve_args())
    assert (s.port, s.record_mcap, s.sim.value) == (8082, False, "lockstep")
    s = ServiceSettings.from_args(_serve_args("--port", "8083", "--record-mcap"))
    assert (s.port, s.record_mcap, s.sim.value) == (8083, True, "lockstep")


def test_a_bad_value_on_the_command_line_is_refused_as_from_the_environment():
    with pytest.raises(ValueError, match="port"):
        ServiceSettings.from_args(_serve_args("--port", "70000"))
    with pytest.raises(ValueError, match="bitrate"):
        ServiceSettings.from_args(_serve_args("--bitrate", "2000000"))      # BusConfig's bound


def test_the_runtime_settings_share_the_service_defaults():
    svc, sys_ = ServiceSettings(), SystemSettings()
    shared = (set(SystemSettings.model_fields) & set(FIELDS)) - {"bus"}
    assert {"sim", "scenario", "robot", "rate_hz", "realtime_priority"} <= shared
    for name in shared - {"realtime_priority", "cpu_latency_us"}:   # off in a bare System on purpose (system.py)
        assert getattr(sys_, name) == getattr(svc, name), name
    assert sys_.realtime_priority is None and svc.realtime_priority == 50
    assert sys_.cpu_latency_us is None and svc.cpu_latency_us == 0
    bus = BusConfig()
    assert (svc.bus, svc.channel, svc.fd, svc.bitrate) == (bus.interface, bus.channel, bus.fd, bus.bitrate)
    built = ServiceSettings(rate_hz=250, realtime_priority=60, sim="lockstep", channel="c").system_settings()
    assert (built.rate_hz, built.realtime_priority, built.sim.value, built.bus.channel) == (250, 60, "lockstep", "c")


def test_bus_load_takes_the_same_defaults():
    args = _parser("bus-load").parse_args(["bus-load"])
    bus = BusConfig()
    assert (args.rate, args.bitrate, args.data_bitrate, args.max_load) == \
        (ServiceSettings().rate_hz, bus.bitrate, bus.data_bitrate, bus.max_load)


def test_docs_api_md_names_every_setting():
    text = (Path(__file__).parents[1] / "docs" / "api.md").read_text()
    assert not [env_var(name) for name in FIELDS if f"`{env_var(name)}`" not in text]


@pytest.mark.parametrize("name", ["realtime_priority", "http_realtime_priority", "cpu_latency_us"])
def test_none_turns_an_optional_real_time_setting_off_from_the_command_line_and_the_environment(name, monkeypatch):
    assert getattr(ServiceSettings(), name) is not None           # on by default
    assert getattr(ServiceSettings.from_args(_serve_args(cli_flag(name), "none")), name) is None
    monkeypatch.setenv(env_var(name), "None")
    assert getattr(ServiceSettings(), name) is None
    with pytest.raises(ValueError, match=name):
        ServiceSettings.from_args(_serve_args(cli_flag(name), "fast"))
