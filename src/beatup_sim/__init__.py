"""beatup_sim: the simulated narrow-loom beat-up mechanism.

The modules at this level are the pure core (no rclpy): :mod:`~beatup_sim.paper` (the seed
paper's equations), :mod:`~beatup_sim.model` (beater and main shaft), :mod:`~beatup_sim.sensor`
and :mod:`~beatup_sim.faults`. The loom node is in :mod:`beatup_sim.ros`, the command-line
tools in :mod:`beatup_sim.tools`.
"""
