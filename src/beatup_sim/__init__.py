"""beatup_sim: the simulated narrow-loom beat-up mechanism (pure core plus the loom node)."""
