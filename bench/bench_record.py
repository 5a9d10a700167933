"""Cost of the recorder's write path per message, beside a 1 kHz control loop.

Two numbers: the rosbags ``Writer.write`` call alone on a serialized JointState (what the
callback spends in the writer), and the whole recorder callback (lock, connection lookup,
count) as :class:`beatup_control.tools.record.BagRecorder` runs it, timed by calling the callback
the executor would call with the bytes the DDS layer hands over. Run:

    .venv/bin/python bench/bench_record.py [N]
"""

from __future__ import annotations

from pathlib import Path
import statistics
import sys
import tempfile
import time

import rclpy
from rclpy.context import Context
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState

from beatup_control.tools.record import BagRecorder


def joint_state_bytes() -> bytes:
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345_000_000
    msg.name = ['beater_joint', 'main_shaft_joint']
    msg.position, msg.velocity, msg.effort = [0.1, 12.3], [1.5, 31.4], [2.5, 0.0]
    return serialize_message(msg)


def per_call(fn, n: int, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean time of ``fn(i)`` over ``n`` calls [s]."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        runs.append((time.perf_counter() - t0) / n)
    return statistics.median(runs)


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
    data = joint_state_bytes()
    with tempfile.TemporaryDirectory() as tmp:
        typestore = get_typestore(Stores.ROS2_JAZZY)
        with Writer(Path(tmp) / 'w', version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            conn = writer.add_connection('/joint_states', 'sensor_msgs/msg/JointState',
                                         typestore=typestore)
            write = per_call(lambda i: writer.write(conn, 1_000_000 * i, data), n)

        context = Context()
        rclpy.init(context=context)
        try:
            recorder = BagRecorder(context, Path(tmp) / 'r', ['joint_states'])
            recorder.start()
            (rec,) = recorder._topics.values()  # the callback the executor calls
            callback = recorder._callback(rec)
            callback(data)  # the first message adds the connection
            whole = per_call(lambda i: callback(data), n)
            t0 = time.perf_counter()
            recorder.close()
            close = time.perf_counter() - t0
            total = recorder.counts['/joint_states']
        finally:
            rclpy.try_shutdown(context=context)
    print(f'{len(data)}-byte JointState, {n} messages x 5 runs (median)')
    print(f'rosbags Writer.write:  {write * 1e6:6.2f} us/message')
    print(f'recorder callback:     {whole * 1e6:6.2f} us/message '
          f'({whole * 1e3 * 100:.2f} % of a 1 ms period per topic)')
    print(f'close of {total} messages: {close * 1e3:.1f} ms')


if __name__ == '__main__':
    main()
