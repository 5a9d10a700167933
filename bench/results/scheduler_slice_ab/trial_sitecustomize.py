"""Trial hook (a ``sitecustomize`` on ``PYTHONPATH``): a fair-scheduler slice for the nodes.

Read ``BEATUP_TRIAL_SLICE_NS``; in the two node processes only (``beatup_sim.ros.node``,
``beatup_control.ros.node``), give the main thread that slice at interpreter start
(``sched_setattr`` ``sched_runtime``); every thread started later inherits it.
"""

import os

ns = int(os.environ.get('BEATUP_TRIAL_SLICE_NS', '0') or 0)
if ns:
    with open('/proc/self/cmdline', 'rb') as f:
        cmd = f.read()
    if b'beatup_sim.ros.node' in cmd or b'beatup_control.ros.node' in cmd:
        import ctypes
        import struct
        libc = ctypes.CDLL(None, use_errno=True)
        attr = struct.pack('IIQiIQQQII', 56, 0, 0, 0, 0, ns, 0, 0, 0, 0)
        buf = ctypes.create_string_buffer(attr, 56)
        if libc.syscall(314, 0, buf, 0) != 0:
            raise OSError(ctypes.get_errno(), 'sched_setattr')
