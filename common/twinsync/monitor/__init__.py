"""A twin's sync monitor: the test on its error against what it receives, scalar and batched."""
