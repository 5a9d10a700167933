# Trial hook: a custom EEVDF slice for the beatup nodes' main thread (inherited by every
# thread started later), from BEATUP_TRIAL_SLICE_NS; other processes untouched.
import os
ns = int(os.environ.get('BEATUP_TRIAL_SLICE_NS', '0') or 0)
if ns:
    with open('/proc/self/cmdline', 'rb') as f:
        cmd = f.read()
    if b'beatup_sim.ros.node' in cmd or b'beatup_control.ros.node' in cmd:
        import ctypes, struct
        libc = ctypes.CDLL(None, use_errno=True)
        buf = ctypes.create_string_buffer(struct.pack('IIQiIQQQII', 56, 0, 0, 0, 0, ns, 0, 0, 0, 0), 56)
        if libc.syscall(314, 0, buf, 0) != 0:
            raise OSError(ctypes.get_errno(), 'sched_setattr')
