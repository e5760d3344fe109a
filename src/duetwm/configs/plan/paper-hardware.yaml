# The paper's real-robot budget: 1 iteration of 500 samples.
samples: 500
iterations: 1
