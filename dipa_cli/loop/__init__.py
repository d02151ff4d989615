"""The steps of Alg. 1 over a dataset folder: train on iterations 1..k, re-estimate Σ."""
