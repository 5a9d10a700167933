"""The pacer: a helper's job runs one slice per token, and never waits on a node that stopped."""

from __future__ import annotations

import mmap
import os
import struct
import subprocess
import sys
import time

import pytest

from beatup_common import pacing

# The helper: a job counting into a shared page (offset 0), paced or not, until the test
# sets the stop byte (offset 8); then it prints its pacer's slices and freed jobs.
_HELPER = '''
import mmap, struct, sys
from beatup_common.pacing import Pacer
fd, page, patience, paced = int(sys.argv[1]), sys.argv[2], float(sys.argv[3]), sys.argv[4]
with open(page, 'r+b') as f:
    mm = mmap.mmap(f.fileno(), 4096)
pacer = Pacer(fd, patience=patience)
def job():
    i = 0
    while not mm[8]:
        i += 1
        mm[0:8] = struct.pack('q', i)
if paced == 'paced':
    with pacer.paced():
        job()
else:
    job()
print(pacer.slices, pacer.freed, flush=True)
'''


class Helper:
    def __init__(self, tmp_path, patience: float = 5.0, paced: bool = True) -> None:
        page = tmp_path / 'page'
        page.write_bytes(bytes(4096))
        with open(page, 'r+b') as f:
            self.mm = mmap.mmap(f.fileno(), 4096)
        self.reader, self.writer = os.pipe()
        self.proc = subprocess.Popen(
            [sys.executable, '-c', _HELPER, str(self.reader), str(page), str(patience),
             'paced' if paced else 'free'],
            pass_fds=[self.reader], stdout=subprocess.PIPE, text=True,
            env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
        os.close(self.reader)
        deadline = time.monotonic() + 30.0
        while self.count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.count() > 0, 'the job did not start'

    def count(self) -> int:
        return struct.unpack('q', self.mm[0:8])[0]

    def settled(self) -> int:
        """The count once it has stopped moving (the pacer holds the job)."""
        last = -1
        for _ in range(100):
            now = self.count()
            if now == last:
                return now
            last = now
            time.sleep(0.05)
        pytest.fail('the count never stopped: the job is not held')

    def finish(self, token: bytes | None = pacing.FREE) -> tuple[int, int]:
        self.mm[8] = 1
        if token is not None:
            pacing.send(self.writer, token)
        out, _ = self.proc.communicate(timeout=30.0)
        os.close(self.writer)
        slices, freed = (int(x) for x in out.split())
        return slices, freed

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def helper(tmp_path):
    made = []

    def make(**kwargs) -> Helper:
        made.append(Helper(tmp_path, **kwargs))
        return made[-1]

    yield make
    for h in made:
        h.kill()


def test_a_paced_job_runs_only_in_the_slices_its_tokens_give(helper):
    h = helper()
    held = h.settled()
    time.sleep(0.3)
    assert h.count() == held  # no token: not one step
    for k in range(3):
        pacing.send(h.writer, pacing.GO)
        time.sleep(0.05)
        after = h.settled()
        assert after > held, f'token {k}: the job did not run its slice'
        held = after
    assert h.finish() == (3, 1)  # three slices, then FREE: it ran free to its end


def test_a_paced_job_runs_free_when_no_token_comes(helper):
    # The node's loop stopped (no period ends, so no token): after the patience, free.
    h = helper(patience=0.2)
    start = h.count()
    time.sleep(1.0)
    assert h.count() > start
    assert h.finish(token=None) == (0, 1)


def test_a_paced_job_runs_free_when_the_node_is_gone(helper):
    h = helper()
    held = h.settled()
    os.close(h.writer)
    h.writer = os.open(os.devnull, os.O_WRONLY)  # for finish(): the pipe's end is gone
    time.sleep(0.2)
    assert h.count() > held
    assert h.finish(token=None) == (0, 1)


def test_a_job_not_paced_is_never_held(helper):
    h = helper(paced=False)
    start = h.count()
    time.sleep(0.2)
    assert h.count() > start
    assert h.finish(token=None) == (0, 0)


def test_the_node_sends_a_token_at_each_idle_instant_then_free_when_the_loop_stops():
    import concurrent.futures
    import threading

    from beatup_common.ros.offpath import PeriodGate
    gate, future, tokens = PeriodGate(timeout=0.2), concurrent.futures.Future(), []

    def loop() -> None:  # five periods, then the loop stops
        for _ in range(5):
            time.sleep(0.02)
            gate.period_done()

    threading.Thread(target=loop).start()
    pacing.pace_until(future, gate.wait, tokens.append)
    assert tokens[-1] == pacing.FREE and set(tokens[:-1]) == {pacing.GO}
    assert 3 <= len(tokens) - 1 <= 5  # one a period (a period ended mid-token may be missed)
    future.set_result(None)
    tokens.clear()
    pacing.pace_until(future, gate.wait, tokens.append)
    assert tokens == []  # done: nothing to pace


def test_a_token_carries_its_slice_a_fixed_share_of_the_period():
    import concurrent.futures
    import threading

    from beatup_common.ros.offpath import PeriodGate
    assert pacing.GO == bytes([20])  # 0.2 ms at 1 kHz, in 10 µs
    assert pacing.token(1e-6) == bytes([1]) and pacing.token(1.0) == bytes([255])
    gate, future, tokens = PeriodGate(timeout=0.2), concurrent.futures.Future(), []

    def loop() -> None:  # a 250 Hz loop: three periods, then it stops
        for _ in range(3):
            time.sleep(0.02)
            gate.period_done()

    threading.Thread(target=loop).start()
    pacing.pace_until(future, gate.wait, tokens.append, period=4e-3)
    assert set(tokens[:-1]) == {bytes([80])} and tokens[-1] == pacing.FREE  # 0.8 ms slices
