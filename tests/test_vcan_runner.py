"""tools/vcan/run_suite.py's host side that runs without a guest: the CPU wake-up latency request."""
import struct

from mrr_hil.realtime import CpuWakeupLatency
from tools.vcan import run_suite


def test_the_suite_runs_with_the_cpus_kept_out_of_idle_halt(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(run_suite.REPO)      # main() changes into it: restored after the test
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(CpuWakeupLatency, "PATH", str(dev))
    monkeypatch.delenv("MRR_HIL_VCAN_CPU_LATENCY_US", raising=False)
    seen = []
    monkeypatch.setattr(run_suite, "_run", lambda extra: seen.append((extra, dev.read_bytes())) or 7)
    assert run_suite.main(["-k", "x"]) == 7                       # the suite's exit code, unchanged
    assert seen == [(["-k", "x"], struct.pack("=i", 0))]          # held while it ran
    assert "held at <= 0 us" in capsys.readouterr().out


def test_none_leaves_the_machines_idle_policy(tmp_path, monkeypatch):
    monkeypatch.chdir(run_suite.REPO)      # main() changes into it: restored after the test
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(CpuWakeupLatency, "PATH", str(dev))
    monkeypatch.setenv("MRR_HIL_VCAN_CPU_LATENCY_US", "none")
    monkeypatch.setattr(run_suite, "_run", lambda extra: 0)
    assert run_suite.main([]) == 0 and dev.read_bytes() == b""


def test_a_request_that_cannot_be_made_does_not_stop_the_suite(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(run_suite.REPO)
    monkeypatch.setattr(CpuWakeupLatency, "PATH", str(tmp_path / "missing"))
    monkeypatch.delenv("MRR_HIL_VCAN_CPU_LATENCY_US", raising=False)
    monkeypatch.setattr(run_suite, "_run", lambda extra: 0)
    assert run_suite.main([]) == 0
    assert "not held" in capsys.readouterr().out
