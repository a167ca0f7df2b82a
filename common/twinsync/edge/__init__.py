"""Edges: a plant's signals from outside twinsync (an OPC UA server, a PLC) stamped as a run's uplink and truth."""
