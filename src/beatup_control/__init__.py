"""beatup_control: DRRD profiles with Ruckig, feedback from python-control, the node."""
