"""The loom node (``loom_sim``) and its node-level parameters."""
