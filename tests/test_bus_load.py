import pytest

from firmware_interface.bus import BusConfig, robot_cycle_load
from firmware_interface.bus_load import BusLoadError, cycle_load, frame_bits, frame_time, require_fits


def test_linux_length_h_figures():
    assert frame_bits(8, stuffing=False) == 111
    assert frame_bits(8) == 135
    assert frame_bits(64, fd=True, stuffing=False) == 579
    assert frame_bits(64, fd=True) == 712
    assert frame_bits(0, stuffing=False) == 47
    assert frame_bits(8, extended=True, stuffing=False) == 131


def test_fd_bitrate_switch_is_faster():
    slow = frame_time(64, 1e6, fd=True)
    fast = frame_time(64, 1e6, fd=True, data_bitrate=5e6)
    assert slow == pytest.approx(712e-6)
    assert fast < slow / 3
    with pytest.raises(ValueError):
        frame_bits(9, fd=True)
    with pytest.raises(ValueError):
        frame_bits(9)


def test_five_joints_at_1khz_refused_with_highest_rate():
    r = cycle_load([8, 8] * 5, 1000, 1_000_000)
    assert r.load == pytest.approx(1.35)
    with pytest.raises(BusLoadError, match=r"highest rate that fits is 518 Hz"):
        require_fits(r)
    assert cycle_load([8, 8] * 5, 518, 1_000_000).fits
    assert not cycle_load([8, 8] * 5, 519, 1_000_000).fits


def test_service_traffic_fits_at_500hz_not_1khz():
    assert robot_cycle_load(BusConfig(), 500).load < 0.70
    with pytest.raises(BusLoadError, match="highest rate"):
        robot_cycle_load(BusConfig(), 1000)
    assert robot_cycle_load(BusConfig(fd=True), 1000).fits
    with pytest.raises(BusLoadError):
        robot_cycle_load(BusConfig(max_load=0.5), 500)
