"""Fleets: N plants of one run, their sharding over twin processes, the live view and the fleet report."""
