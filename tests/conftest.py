"""Test-wide setup: every pytest run talks DDS on its own domain, on localhost only.

The variables are set before any test imports rclpy, and are inherited by subprocesses, so two
runs on one machine (or a run beside a live loom) never discover each other.
"""

import os
import random

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
if 'ROS_DOMAIN_ID' not in os.environ:
    os.environ['ROS_DOMAIN_ID'] = str(random.SystemRandom().randrange(1, 200))
os.environ.setdefault('ROS_LOG_DIR', os.path.join('/tmp', f'beatup-ros-log-{os.getpid()}'))
