"""beatup_control: the beat-up controller.

The modules at this level are the pure core (no rclpy): DRRD profiles with Ruckig
(:mod:`~beatup_control.profile`), feedback designed with python-control
(:mod:`~beatup_control.design`), the runtime law (:mod:`~beatup_control.law`), the controller
that ties them (:mod:`~beatup_control.controller`), metrics, and the closed loop without ROS
(:mod:`~beatup_control.offline`, :mod:`~beatup_control.batch`, :mod:`~beatup_control.loss`).
The controller node is in :mod:`beatup_control.ros`; recording, bags, reports, the monitor and
the demo are in :mod:`beatup_control.tools`.
"""

import os

# One OpenBLAS thread unless the environment says otherwise (read when numpy or scipy loads
# OpenBLAS, so it counts for each library loaded after this package). Every matrix the core
# factors is 2x2 to 4x4 (the feedback design), where a second thread gains nothing; but a
# design's scipy LAPACK calls (the ZOH exponential, the Riccati solves) wake scipy's OpenBLAS
# worker, which then spins on the other core for ~0.1 s (2^28 cycles) waiting for more work:
# CPU taken, on a 2-core machine, from the loop, the loom or the other node. The results are
# the same bits with one thread or two (bench/offline_ab.py checks them).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
