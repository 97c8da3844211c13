"""Reference values for the one-sided Welch test, TOST and Holm tests in experiments/tests/report.rs.

Run:  python experiments/tests/reference/stats_reference.py
(scipy 1.17.1, numpy 2.4.6, statsmodels 0.15.0 when these constants were made). Prints the Rust
constants that the tests paste; nothing of the Rust code is used here.

- one-sided Welch: scipy.stats.ttest_ind(a - theta0, b, equal_var=False, alternative=...)
- TOST: statsmodels.stats.weightstats.ttost_ind(a, b, -delta, delta, usevar="unequal") and,
  independently, max of the two scipy one-sided tests
- Holm: statsmodels.stats.multitest.multipletests(p, method="holm") and a direct step-down loop
"""
import numpy as np
from scipy import stats
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.weightstats import ttost_ind

SAMPLES = [
    ("n5_close", [9.99, 9.98, 9.995, 9.97, 9.985], [9.9, 9.95, 9.92, 9.97, 9.91]),
    ("n2_n3", [1.0, 2.0], [3.0, 5.0, 4.5]),
    ("unequal_n_var", [3.1, 2.9, 3.3, 3.0, 2.8, 3.2, 3.05], [2.0, 4.5, 3.9]),
    ("tiny_p", [10.0, 10.1, 9.9, 10.05, 9.95], [1.0, 1.2, 0.8, 1.1, 0.9]),
    ("n10_equivalent", [2.95, 2.96, 2.97, 2.955, 2.965, 2.96, 2.958, 2.962, 2.951, 2.969],
     [2.949, 2.952, 2.96, 2.94, 2.955, 2.945, 2.962, 2.95, 2.948, 2.953]),
]
THETA0 = [0.0, 0.05, -0.3]
MARGINS = [0.01, 0.03, 0.1, 1.0]
HOLM = [
    ("distinct", [0.01, 0.04, 0.03, 0.005, 0.2]),
    ("ties_and_cap", [0.02, 0.02, 0.5, 0.9, 0.001, 0.02]),
    ("non_monotone_raw", [0.012, 0.0121, 0.013, 0.5]),
    ("single", [0.03]),
    ("study_like", [0.6387, 0.4536, 0.0215, 0.5192, 0.000377, 0.00485, 0.000449, 0.00106, 1.85e-12]),
]


def fmt(xs):
    return "&[" + ", ".join(repr(float(x)) for x in xs) + "]"


def holm_by_hand(p):
    m = len(p)
    order = sorted(range(m), key=lambda i: p[i])
    out = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def r(x):
    return repr(float(x))


def one_sided(a, b, theta0):
    """scipy's Welch test of a - theta0 against b, both alternatives."""
    return tuple(stats.ttest_ind(a - theta0, b, equal_var=False, alternative=alt) for alt in ("greater", "less"))


print("const SAMPLES: &[(&str, &[f64], &[f64])] = &[")
for name, a, b in SAMPLES:
    print(f'    ("{name}", {fmt(a)}, {fmt(b)}),')
print("];")
print("// sample, theta0, t, df, p (greater), p (less)")
print("const ONE_SIDED_SCIPY: &[(&str, f64, f64, f64, f64, f64)] = &[")
for name, a, b in SAMPLES:
    a, b = np.array(a), np.array(b)
    for th in THETA0:
        g, l = one_sided(a, b, th)
        print(f'    ("{name}", {th!r}, {r(g.statistic)}, {r(g.df)}, {r(g.pvalue)}, {r(l.pvalue)}),')
print("];")
print("// sample, margin, TOST p")
print("const TOST_STATSMODELS: &[(&str, f64, f64)] = &[")
for name, a, b in SAMPLES:
    a, b = np.array(a), np.array(b)
    for d in MARGINS:
        p_sm = ttost_ind(a, b, -d, d, usevar="unequal")[0]
        p1, p2 = one_sided(a, b, -d)[0].pvalue, one_sided(a, b, d)[1].pvalue
        assert abs(p_sm - max(p1, p2)) <= 1e-12 * max(1e-300, p_sm), (name, d, p_sm, p1, p2)
        print(f'    ("{name}", {d!r}, {r(p_sm)}),')
print("];")
print("// name, p, Holm-adjusted p")
print("const HOLM_STATSMODELS: &[(&str, &[f64], &[f64])] = &[")
for name, p in HOLM:
    sm = multipletests(p, method="holm")[1]
    hand = holm_by_hand(p)
    assert np.allclose(sm, hand, rtol=1e-15, atol=0), (name, sm, hand)
    print(f'    ("{name}", {fmt(p)}, {fmt(sm)}),')
print("];")
