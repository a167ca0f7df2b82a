"""Scoring a run: the metrics, their streaming form, the bounds and recovery after a service was down."""
