"""The uplink between plant and cloud: impairment models (fixed delay with loss, netem-like profiles) and the
batched delivery schedule. Pure: no transport, no clock."""
