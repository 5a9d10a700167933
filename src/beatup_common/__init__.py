"""beatup_common: what both nodes and every tool share: the contract and the plumbing.

Pure: :mod:`~beatup_common.schema` (validated parameter dataclasses), :mod:`~beatup_common.config`
(where the YAML files are), :mod:`~beatup_common.records` (one impact). ROS:
:mod:`~beatup_common.interfaces` (topic and joint names, QoS, the impact message) and the
sub-package :mod:`beatup_common.ros` (message checks, parameter binding, executor, loop trace).
It imports nothing else of beatup. docs/ARCHITECTURE.md has the layers.
"""
