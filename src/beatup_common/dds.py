"""The DDS transports of every beatup executable: UDP only, no shared memory.

Fast DDS's shared-memory transport stalls a whole process for about a third of a second the
first time it sends to a participant that has just joined (any ``ros2`` command): the health
check of the newcomer's port can fail on a healthy idle port and then sleeps in a receive
thread while it holds the participant's send lock, so every publish of the process waits
(docs/realtime.md). The loom and the controller therefore run on UDP alone.

:func:`configure` chooses, from the environment, before the first participant of the process
is created (before ``rclpy.init``), and changes only this process's environment:

- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (or ``ROS_LOCALHOST_ONLY=1``): rmw_fastrtps adds
  shared memory itself under LOCALHOST, whatever the environment says. So the range becomes
  ``SYSTEM_DEFAULT`` and the profile ``config/fastdds_localhost.xml`` does what LOCALHOST
  did, on UDP alone: UDPv4 bound to 127.0.0.1, no multicast, discovery announced to the
  participant ports of 127.0.0.1. Discovery stays on this host, and every other participant
  of this host still meets the node (they talk UDP to it, as it offers no shared memory).
- any other range (SUBNET, the ROS 2 default, or SYSTEM_DEFAULT), or LOCALHOST with
  ``ROS_STATIC_PEERS``: discovery is left as it is and Fast DDS's built-in transports are
  narrowed to UDPv4 (``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``), unless that variable is set.
  (LOCALHOST with static peers keeps shared memory: rmw_fastrtps adds it there.)
- left alone: a profile of the user's (``FASTRTPS_DEFAULT_PROFILES_FILE``,
  ``FASTDDS_DEFAULT_PROFILES_FILE`` or ``DEFAULT_FASTRTPS_PROFILES.xml`` in the working
  directory), another RMW than rmw_fastrtps_cpp, or ``BEATUP_DDS_PROFILE=off`` (the stock
  transports, shared memory included).

This module imports nothing from ROS.
"""

from __future__ import annotations

from collections.abc import MutableMapping
import os
from pathlib import Path

from beatup_common.config import config_file

__all__ = ['ENV', 'PROFILE', 'discovery_range', 'configure']

#: ``off`` keeps the stock transports; unset or ``auto``: :func:`configure` chooses.
ENV = 'BEATUP_DDS_PROFILE'
#: The Fast DDS XML profile used under LOCALHOST (in ``config/``, installed in share/beatup).
PROFILE = 'fastdds_localhost.xml'
_USER_PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
_CWD_PROFILE = 'DEFAULT_FASTRTPS_PROFILES.xml'


def discovery_range(environ: MutableMapping[str, str]) -> str:
    """Return the discovery range rcl will use: the variable, else LOCALHOST_ONLY, else SUBNET.

    (rcl of Jazzy: an empty ``ROS_AUTOMATIC_DISCOVERY_RANGE`` means SUBNET unless the
    deprecated ``ROS_LOCALHOST_ONLY=1`` is set.)
    """
    value = environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip().upper()
    if value:
        return value
    return 'LOCALHOST' if environ.get('ROS_LOCALHOST_ONLY', '') == '1' else 'SUBNET'


def configure(environ: MutableMapping[str, str] | None = None,
              cwd: Path | None = None) -> str:
    """Choose the transports (see the module docstring); return a sentence for the log.

    ``environ`` defaults to ``os.environ`` (changed in place: call before ``rclpy.init``).
    """
    environ = os.environ if environ is None else environ
    cwd = Path.cwd() if cwd is None else cwd
    choice = environ.get(ENV, 'auto').strip().lower()
    if choice == 'off':
        return f'DDS transports: stock ({ENV}=off), shared memory included'
    if choice not in ('', 'auto'):
        return f'DDS transports: stock, {ENV}={environ[ENV]!r} is not auto or off'
    rmw = environ.get('RMW_IMPLEMENTATION', '')
    if rmw and rmw != 'rmw_fastrtps_cpp':
        return f'DDS transports: those of {rmw} (the beatup profile is for Fast DDS)'
    for var in _USER_PROFILE_VARS:
        if environ.get(var):
            return f'DDS transports: the profile of {var}={environ[var]}'
    if (cwd / _CWD_PROFILE).is_file():
        return f'DDS transports: the profile {_CWD_PROFILE} of the working directory'
    scope = discovery_range(environ)
    if scope == 'LOCALHOST' and not environ.get('ROS_STATIC_PEERS', '').strip():
        try:
            profile = config_file(PROFILE)
        except FileNotFoundError as err:
            return f'DDS transports: stock, with shared memory ({err})'
        environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
        environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
        environ.pop('ROS_LOCALHOST_ONLY', None)
        return f'DDS transports: UDPv4 on 127.0.0.1, discovery on this host ({profile.name})'
    if scope == 'LOCALHOST':
        return ('DDS transports: stock, with shared memory (LOCALHOST with ROS_STATIC_PEERS; '
                'rmw_fastrtps adds shared memory there)')
    builtin = environ.get('FASTDDS_BUILTIN_TRANSPORTS', '')
    if builtin:
        return f'DDS transports: FASTDDS_BUILTIN_TRANSPORTS={builtin} (as set)'
    environ['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    return f'DDS transports: UDPv4 only, discovery range {scope}'
