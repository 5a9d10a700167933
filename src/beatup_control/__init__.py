"""beatup_control: the beat-up controller.

The modules at this level are the pure core (no rclpy): DRRD profiles with Ruckig
(:mod:`~beatup_control.profile`), feedback designed with python-control
(:mod:`~beatup_control.design`), the runtime law (:mod:`~beatup_control.law`), the controller
that ties them (:mod:`~beatup_control.controller`), metrics, and the closed loop without ROS
(:mod:`~beatup_control.offline`, :mod:`~beatup_control.batch`, :mod:`~beatup_control.loss`).
The controller node is in :mod:`beatup_control.ros`; recording, bags, reports, the monitor and
the demo are in :mod:`beatup_control.tools`.
"""
