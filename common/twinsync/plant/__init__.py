"""The plant side: the nonlinear ball and beam, its local controller, faults, scenarios and the local loop,
scalar and batched."""
