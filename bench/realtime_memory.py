"""Memory the ``lock_memory`` parameter costs: each node's resident and locked size, off and on.

Starts ``loom_sim`` and ``beatup_controller`` (config/controller.yaml, config/loom.yaml) one at
a time with ``lock_memory:=false`` and ``:=true``, waits until each runs (its start-up line)
and 3 s more, and reads ``VmSize``, ``VmRSS`` and ``VmLck`` from ``/proc/<pid>/status``.
``mlockall`` needs root or CAP_IPC_LOCK: where it is refused the node logs it and VmLck is 0.

    .venv/bin/python bench/realtime_memory.py       # writes bench/results/realtime_memory.md
"""

from __future__ import annotations

from pathlib import Path
import subprocess
import sys
import time

from benchlib import CONTROLLER_MODULE, REPO, SIM_MODULE, node_command, ros_env

READY = {SIM_MODULE: 'realtime: state', CONTROLLER_MODULE: 'active: DRRD'}
NAMES = {SIM_MODULE: 'loom_sim', CONTROLLER_MODULE: 'beatup_controller'}


def measure(module: str, lock: bool) -> dict[str, int]:
    """Return VmSize, VmRSS and VmLck [kB] of one node 3 s after it runs."""
    cmd = node_command(module, {'lock_memory': lock, 'mode': 'realtime'}
                       if module == SIM_MODULE else {'lock_memory': lock})
    proc = subprocess.Popen(cmd, env=ros_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        seen = ''
        while READY[module] not in seen:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f'{module} ended: {seen}')
            seen += line
        time.sleep(3.0)
        status = Path(f'/proc/{proc.pid}/status').read_text().splitlines()
        return {line.split(':')[0]: int(line.split()[1]) for line in status
                if line.startswith(('VmSize', 'VmRSS', 'VmLck'))}
    finally:
        proc.send_signal(2)
        proc.wait(timeout=60)


def main() -> int:
    """Measure both nodes off and on; print and write the markdown table."""
    rows = ['`python bench/realtime_memory.py`', '',
            '| node | lock_memory | VmSize [MB] | VmRSS [MB] | VmLck [MB] |',
            '|---|---|---|---|---|']
    for module in (SIM_MODULE, CONTROLLER_MODULE):
        for lock in (False, True):
            m = measure(module, lock)
            rows.append(f'| {NAMES[module]} | {str(lock).lower()} | {m["VmSize"] / 1024:.0f} | '
                        f'{m["VmRSS"] / 1024:.0f} | {m["VmLck"] / 1024:.0f} |')
            print(rows[-1], file=sys.stderr, flush=True)
    text = '\n'.join(rows) + '\n'
    (REPO / 'bench' / 'results' / 'realtime_memory.md').write_text(text)
    print(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
