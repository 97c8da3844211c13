"""Power of Fisher's exact test (two-sided, alpha = 0.05) with 40 seeds per arm, by simulation.

Run:  python docs/results/ball-in-a-hole/fisher_power.py   (numpy, scipy)
One arm succeeds with p1 = 0.825 (the mean of the two arms' 32/40 and 34/40 with the realistic
camera); the other with p2. Prints p2 and the share of 2000 simulated experiments in which
Fisher's test rejects equal rates; then the same for 80 % against 40 % at n seeds per arm.
"""
import numpy as np
from scipy import stats

rng = np.random.default_rng(0)
n = 40


def power(p1, p2, sims=2000, n=n):
    a = rng.binomial(n, p1, sims)
    b = rng.binomial(n, p2, sims)
    return np.mean([stats.fisher_exact([[x, n - x], [y, n - y]]).pvalue < 0.05 for x, y in zip(a, b)])


for p2 in [0.6, 0.55, 0.5, 0.45]:
    print(f"p2 = {p2}: power {power(0.825, p2):.3f}")

for k in [20, 25, 30, 40]:
    print(f"0.8 vs 0.4 with {k} seeds per arm: power {power(0.8, 0.4, n=k):.3f}")
