"""The executor the nodes spin must fire timers, stay idle when idle, and stop on signals.

rclpy's EventsExecutor in these wheels has been seen spinning at 100 % CPU with a timer that
never fired, and ignoring SIGINT under spin(); these tests catch either.
"""

import os
import signal
import subprocess
import sys
import time

import pytest

from beatup_common.ros.executors import make_executor

SCRIPT = r'''
import sys, time
import rclpy
from beatup_common.ros.executors import make_executor, spin
rclpy.init()
node = rclpy.create_node('timer_probe')
fired = [0]
def tick():
    fired[0] += 1
    if fired[0] == 200:
        print('fired 200', flush=True)
node.create_timer(0.005, tick)
executor = make_executor(kind=sys.argv[1])
executor.add_node(node)
t0, c0 = time.monotonic(), time.process_time()
spin(executor)
wall, cpu = time.monotonic() - t0, time.process_time() - c0
print(f'done fired={fired[0]} wall={wall:.3f} cpu={cpu:.3f}',
      flush=True)
node.destroy_node()
rclpy.try_shutdown()
'''


@pytest.mark.parametrize('kind', ['events', 'single'])
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_spin_fires_timers_and_stops_on_signal(kind, sig):
    proc = subprocess.Popen([sys.executable, '-c', SCRIPT, kind], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        line = proc.stdout.readline()  # blocks until 200 timer callbacks ran (1 s at 200 Hz)
        assert line.strip() == 'fired 200', proc.stderr.read() if proc.poll() else line
        time.sleep(1.0)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    fields = dict(item.split('=') for item in out.split()[1:])
    fired, wall, cpu = int(fields['fired']), float(fields['wall']), float(fields['cpu'])
    # the timer kept firing after the first 200 (about 200 per second of spinning) ...
    assert fired >= 300
    # ... and the process was not busy-looping: an idle 200 Hz timer costs far less than a core
    # (a spinning executor shows cpu close to wall).
    assert cpu < 0.5 * wall, (cpu, wall)


def test_unknown_executor_is_refused():
    with pytest.raises(ValueError, match='not one of'):
        make_executor(kind='multi')
