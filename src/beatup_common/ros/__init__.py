"""ROS plumbing both nodes use: message checks, ROS parameters, the executor, the loop trace."""
