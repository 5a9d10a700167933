"""Command-line tools of the simulator (``beatup_paper``)."""
