"""Studies in one process: the paper's experiment, Monte Carlo over many runs, sweeps, the model cache."""
