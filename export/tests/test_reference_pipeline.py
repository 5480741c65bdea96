"""The benchmark's Python reference pipeline (benches/python/reference_pipeline.py) keeps the
runtime's bad-input policies for timestamps and ranges (runtime/src/pipeline.rs, imu.rs): a sample
more than max_gap_s ahead is held until the next one and dropped, alone when the next one comes
between (a stamp ahead), a clock that jumps back starts a new time base after 20 samples in a row
more than 1 s behind, samples less far behind are dropped until the stream catches up, and a
reading beyond any IMU's range is dropped without restarting the filter. The network's window step is stubbed out: these policies
act before it."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benches" / "python"))
import reference_pipeline as rp  # noqa: E402


@pytest.fixture(scope="module")
def euroc():
    """EuRoC V1_01's first 40 s."""
    return rp.load_sequence(ROOT / "data" / "eval" / "euroc_V1_01_easy", 8000)


def _run(seq, monkeypatch, edit=None):
    """Pushes the (edited) samples through the reference pipeline; its counters and last pose."""
    monkeypatch.setattr(rp.Pipeline, "run_window", lambda self, end_index: None)
    t, acc, gyro = seq["t"].copy(), seq["acc"].copy(), seq["gyro"].copy()
    if edit is not None:
        t, acc, gyro = edit(t, acc, gyro)
    p = rp.Pipeline(None, 500, 3, seq["gravity"])
    last = None
    for k in range(len(t)):
        out = p.push(int(t[k]), acc[k], gyro[k])
        if out is not None:
            last = out
    return p.c, last, t


def test_a_clean_stream_drops_nothing(euroc, monkeypatch):
    c, last, t = _run(euroc, monkeypatch)
    dropped = (c["dropped_time_not_advancing"], c["clock_jumps"], c["dropped_out_of_range"])
    assert dropped == (0, 0, 0) and c["filter_restarts"] == 0
    assert last[0] == int(t[-1])


def test_one_sample_stamped_far_ahead_is_dropped_alone(euroc, monkeypatch):
    def ahead(t, acc, gyro):
        t[4000] += 10**12
        t[6000] += 3 * 10**8
        return t, acc, gyro

    clean, _, _ = _run(euroc, monkeypatch)
    c, last, t = _run(euroc, monkeypatch, ahead)
    assert (c["dropped_stamped_ahead"], c["dropped_after_gap"], c["gaps"]) == (2, 0, 0)
    assert (c["clock_jumps"], c["dropped_time_not_advancing"], c["filter_restarts"]) == (0, 0, 0)
    assert c["samples_used"] == clean["samples_used"] - 2
    assert last[0] == int(t[-1]), "poses go on to the end of the stream"


def test_two_samples_stamped_far_ahead_start_a_new_time_base(euroc, monkeypatch):
    def ahead(t, acc, gyro):
        t[4000:4002] += 10**12
        return t, acc, gyro

    c, last, t = _run(euroc, monkeypatch, ahead)
    assert (c["clock_jumps"], c["dropped_time_not_advancing"]) == (1, rp.CLOCK_JUMP_SAMPLES - 1)
    # the first held and dropped, the second taken after the gap, then the new time base
    assert (c["dropped_after_gap"], c["gaps"], c["filter_restarts"]) == (1, 1, 2)
    assert last[0] == int(t[-1]), "poses go on to the end of the stream"


def test_samples_re_sent_less_than_a_second_behind_are_dropped(euroc, monkeypatch):
    def resend(t, acc, gyro):
        k = np.r_[0:3100, 3000:3100, 3100:len(t)]
        return t[k], acc[k], gyro[k]

    c, _, _ = _run(euroc, monkeypatch, resend)
    assert (c["clock_jumps"], c["dropped_time_not_advancing"]) == (0, 100)


def test_a_reading_beyond_any_imu_range_is_dropped(euroc, monkeypatch):
    def spike(t, acc, gyro):
        acc[4000, 0] = 5000.0
        gyro[5000, 2] = -400.0
        return t, acc, gyro

    c, _, _ = _run(euroc, monkeypatch, spike)
    assert c["dropped_out_of_range"] == 2
    assert (c["filter_restarts"], c["filter_rejected_samples"]) == (0, 0)
