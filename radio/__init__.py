"""Everything between the fleet's processes: the wire (key expressions and message schemas),
Zenoh sessions and their flags, re-sends, link impairment (simulated and in the kernel), the
MCAP recorder and the one process lifecycle. It imports nothing of the other packages."""
