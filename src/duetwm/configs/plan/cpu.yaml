# Fits the 2-core CPU demo (tiny predictor, seconds per step).
samples: 128
topk: 16
iterations: 2
temperature: 0.1
chunk_size: 256
