"""The controller node (``beatup_controller``) and its node-level parameters."""
