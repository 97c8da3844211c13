"""Reference values for Fisher's exact test and the permutation test in experiments/tests/report.rs.

Run:  python experiments/tests/reference/ball_stats_reference.py
(scipy and numpy versions are printed with the constants). Prints the Rust constants that the
tests paste; nothing of the Rust code is used here.

- Fisher: scipy.stats.fisher_exact([[a, na - a], [b, nb - b]], alternative="two-sided")
- permutation: scipy.stats.permutation_test((a, b), mean difference, permutation_type="independent",
  alternative="two-sided", n_resamples=inf) — exact: every split enumerated
"""
import numpy as np
import scipy
from scipy import stats

FISHER = [(3, 5, 2, 5), (4, 5, 5, 5), (24, 30, 12, 30), (0, 10, 6, 10), (7, 12, 3, 15), (30, 30, 0, 30),
          (1, 40, 2, 40), (16, 40, 32, 40)]
PERMUTATION = [
    ("bimodal_5_5", [0.98, 0.95, 0.11, 0.97, 0.10], [0.12, 0.96, 0.09, 0.11, 0.99]),
    ("shift_6_4", [1.2, 1.5, 1.1, 1.9, 1.4, 1.6], [0.4, 0.9, 0.7, 0.3]),
    ("ties_4_4", [1.0, 1.0, 2.0, 3.0], [1.0, 2.0, 2.0, 0.0]),
    ("n8_8", [0.61, 0.95, 0.12, 0.88, 0.97, 0.10, 0.93, 0.90],
     [0.11, 0.35, 0.96, 0.08, 0.12, 0.94, 0.10, 0.41]),
    # 705 432 splits: more than the Rust side enumerates (it samples); scipy's exact value.
    ("n11_11", [0.61, 0.95, 0.12, 0.88, 0.97, 0.10, 0.93, 0.90, 0.13, 0.96, 0.92],
     [0.11, 0.35, 0.96, 0.08, 0.12, 0.94, 0.10, 0.41, 0.95, 0.09, 0.14]),
]


def diff(x, y, axis):
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


print(f"// scipy {scipy.__version__}, numpy {np.__version__}")
print("const FISHER_SCIPY: &[(u64, u64, u64, u64, f64)] = &[")
for a, na, b, nb in FISHER:
    p = stats.fisher_exact([[a, na - a], [b, nb - b]], alternative="two-sided").pvalue
    print(f"    ({a}, {na}, {b}, {nb}, {float(p)!r}),")
print("];")
print("#[allow(clippy::type_complexity)]")
print("const PERMUTATION_SCIPY: &[(&str, &[f64], &[f64], f64)] = &[")
for name, a, b in PERMUTATION:
    r = stats.permutation_test((a, b), diff, permutation_type="independent", alternative="two-sided",
                               n_resamples=np.inf, vectorized=True, batch=20000)
    print(f"    (\"{name}\", &{a}, &{b}, {float(r.pvalue)!r}),")
print("];")
