"""Tools around a running loom: recorder, bag reading and repair, report, monitor, demo."""
