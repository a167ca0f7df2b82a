"""The fleet services: one process per stage hosting every plant of a fleet."""
