"""Participants joining and leaving beside the realtime loop: the loop must not notice.

The realtime loom (``loom_sim``) and the controller (``beatup_controller``) run as
executables while a busy-loop process keeps a core busy and participants join the graph one
after the other, each a fresh process with the stock transports (shared memory and UDP), as
a ``ros2`` command does. The run is ``bench/graph_changes.py``'s (the same harness, fewer
joins): the loom's trace gives the stamp of every state it sent, its /diagnostics the
periods it skipped and its watchdog trips, the controller's log its new time lines.

- ``udp``, the transports every beatup executable uses (``beatup_common.dds``): no gap of
  more than 5 periods between consecutive ``joint_states`` stamps, no skipped period and no
  overrun at the loom (a stall of the loom's process), no new time line and no stale state
  at the controller (a stall of the controller's process: its states arrive in a burst, the
  older ones lost), and no watchdog trip: every command carries ``command_horizon`` (20)
  periods of forecast, so the loom trips only when no command has come for 22 periods.
- ``stock`` (``BEATUP_DDS_PROFILE=off``): the same checks, expected to fail. Fast DDS's
  shared-memory transport stalls a process for about 1/3 s when it first sends to a
  newcomer whose port fails the health check, which happens for some joins, not all (at
  SCHED_FIFO here the 24-join run of bench/results showed it, its 12-join run did not;
  docs/realtime.md). So this half is an
  ``xfail(strict=False)``: it documents the failure and its reason, and a lucky run that
  shows no stall is reported as XPASS, not as an error. ``bench/graph_changes.py`` counts
  the stalls over many joins.

Where the process may use SCHED_FIFO, both nodes run with ``thread_priority:=50`` so that
other users of the machine cannot starve them (which would make gaps of their own, with any
transport); elsewhere they run at the default priority and the udp half needs an idle core.
There a SCHED_FIFO 60 probe thread times its own 1 ms sleeps beside the run: when it woke
more than 5 periods late, the virtual machine itself did not run for that long (its host
took the cores; seen here while the VM's clock drifted), and a run with problems is skipped
with that reason instead of failed: a stall of the whole machine says nothing of the
transports.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
import sys
import threading
import time

import pytest

from beatup_common.realtime import fifo_permitted

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))
import graph_changes  # noqa: E402  (bench/graph_changes.py: the harness)

pytestmark = pytest.mark.slow

JOINS = 12
MAX_GAP = 5  # periods
STOCK_STALLS = ('Fast DDS shared-memory transport: the health check of a newcomer\'s port '
                'sleeps ~333 ms holding the send lock for some joins (eProsima Fast-DDS '
                'SharedMemGlobal::open_port_internal); not every run of joins hits it')


def problems(r: dict) -> list[str]:
    """What went wrong in one run of :func:`graph_changes.run` (empty: the loop was smooth)."""
    found = []
    if r['max_stamp_gap'] > MAX_GAP:
        found.append(f'a gap of {r["max_stamp_gap"]:.0f} periods between joint_states stamps '
                     f'({r["stamp_gaps_over_5"]} gaps over {MAX_GAP})')
    for key in ('loom_sim.skipped_periods', 'loom_sim.overruns', 'loom_sim.watchdog_trips',
                'beatup_controller.resyncs', 'beatup_controller.stale_events'):
        if r['diagnostics'][key] != 0:
            found.append(f'{key} rose by {r["diagnostics"][key]}')
    if r['new_time_lines']:
        found.append(f'{r["new_time_lines"]} new time line(s) in the controller log')
    if found:  # context for the reader, not a criterion (see the module docstring)
        found.append(f'(oldest command the loom held: {r["max_command_age"]} periods; '
                     f'longest run of late answers {r["longest_unserved_run"]})')
    return found


class MachineProbe:
    """A SCHED_FIFO 60 thread beside the run that sleeps a period at a time, timing itself.

    Above the nodes' priority nothing in this VM delays it: a wake-up later than ``MAX_GAP``
    periods means the VM itself did not run (its host took the cores), which the loop's
    gaps cannot be told from. Seen on this machine while its clock drifted against the
    steady clock.
    """

    def __init__(self) -> None:
        self.worst = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
        period = 1e-3
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(period)
            late = time.monotonic() - t - period
            if late > self.worst:
                self.worst = late

    def __enter__(self) -> MachineProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@pytest.mark.parametrize('variant', [
    'udp', pytest.param('stock', marks=pytest.mark.xfail(strict=False, reason=STOCK_STALLS))])
def test_joins_leave_the_realtime_loop_alone(variant, tmp_path):
    env_extra, _ = graph_changes.VARIANTS[variant]
    fifo = fifo_permitted(60)
    params = {'thread_priority': 50} if fifo else {}
    with contextlib.ExitStack() as stack:
        probe = stack.enter_context(MachineProbe()) if fifo else None
        r = graph_changes.run(variant, JOINS, env_extra=env_extra, params=params,
                              folder=tmp_path, progress=False)
    # The run itself worked: every joiner met both nodes, /diagnostics came before and after.
    assert all(m is not None for m in r['met']), r['met']
    assert min(r['diagnostics_before'].values()) >= 0, r['diagnostics_before']
    assert r['periods'] > 1000 * r['seconds'] * 0.9
    transports = [line for line in r['realtime_log'] if 'DDS transports' in line]
    assert len(transports) == 2
    assert all(('UDPv4 on 127.0.0.1' in line) == (variant == 'udp') for line in transports)
    found = problems(r)
    if found and probe is not None and probe.worst > MAX_GAP * 1e-3:
        pytest.skip(f'{variant}: the machine itself stalled {probe.worst * 1e3:.1f} ms (a '
                    f'SCHED_FIFO probe beside the nodes): {"; ".join(found)} cannot be told '
                    f'from it (logs and traces: {tmp_path})')
    assert not found, f'{variant}: {"; ".join(found)} (logs and traces: {tmp_path})'
