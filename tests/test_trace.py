"""The opt-in loop trace the benchmarks read (``BEATUP_TRACE``): rows kept, counted, dumped."""

from types import SimpleNamespace

import numpy as np

from beatup_common.ros.trace import LoopTrace


def _msg(sec, nanosec):
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec)))


def test_wrapped_calls_and_recorded_work_are_kept_counted_and_dumped(tmp_path):
    trace = LoopTrace(tmp_path / 'node-1.npz', capacity=3)
    seen = []
    send = trace.wrap('state', seen.append)
    for k in range(5):
        send(_msg(2, k * 1_000_000))
    assert len(seen) == 5  # every call goes through; the rows past the capacity are not kept
    trace.record('diagnostics', 0, 100, 350)
    trace.record('diagnostics', 0, 1_000_100, 1_000_400)
    trace.meta['stamp_base_ns'] = 7
    trace.dump()
    with np.load(tmp_path / 'node-1.npz') as data:
        rows = data['state']
        assert rows.shape == (3, 3) and int(data['state_calls']) == 5
        assert rows[:, 0].tolist() == [2_000_000_000, 2_001_000_000, 2_002_000_000]
        assert (rows[:, 2] >= rows[:, 1]).all()
        assert data['diagnostics'].tolist() == [[0, 100, 350], [0, 1_000_100, 1_000_400]]
        assert int(data['diagnostics_calls']) == 2 and int(data['meta_stamp_base_ns']) == 7
