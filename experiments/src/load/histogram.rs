//! The latency histogram of a load run: log-spaced buckets, 1/64 precision, mergeable.

use std::time::Duration;

/// Sub-buckets per power of two: values are kept to within 1/64 (1.6 %) of their true value.
const SUB_BITS: u32 = 6;
const SUB: u64 = 1 << SUB_BITS;
/// Samples are clamped below 2^44 ns (4.9 hours) for the buckets (the max stays exact).
const MAX_BITS: u32 = 44;

/// A log-bucket latency histogram in nanoseconds (HDR-like: exact below 64 ns, then 64 linear
/// sub-buckets per power of two), mergeable, fixed size, no allocation per sample.
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Vec<u64>,
    total: u64,
    max: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { counts: vec![0; (MAX_BITS - SUB_BITS + 1) as usize * SUB as usize], total: 0, max: 0 }
    }
}

impl Histogram {
    fn bucket(v: u64) -> usize {
        if v < SUB {
            return v as usize;
        }
        let exp = 63 - v.leading_zeros(); // ≥ SUB_BITS
        let shift = exp - SUB_BITS;
        let sub = (v >> shift) - SUB; // 0..SUB
        ((shift as u64 + 1) * SUB + sub) as usize
    }

    /// The largest value of bucket `i` (what a percentile in it reports: never optimistic).
    fn upper(i: usize) -> u64 {
        let (block, sub) = ((i as u64) / SUB, (i as u64) % SUB);
        if block == 0 {
            return sub;
        }
        let shift = block - 1;
        ((SUB + sub + 1) << shift) - 1
    }

    /// Adds one sample.
    pub fn record(&mut self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.counts[Self::bucket(ns.min((1 << MAX_BITS) - 1))] += 1;
        self.total += 1;
        self.max = self.max.max(ns);
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.total += other.total;
        self.max = self.max.max(other.max);
    }

    /// Samples recorded.
    #[must_use]
    pub fn count(&self) -> u64 {
        self.total
    }

    /// The `q`-quantile (0..=1), at most 1.6 % above the true value (and never above the max).
    #[must_use]
    pub fn quantile(&self, q: f64) -> Duration {
        if self.total == 0 {
            return Duration::ZERO;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Duration::from_nanos(Self::upper(i).min(self.max));
            }
        }
        Duration::from_nanos(self.max)
    }

    /// The largest sample.
    #[must_use]
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_quantiles_are_within_the_bucket_precision() {
        let mut h = Histogram::default();
        for us in 1..=10_000u64 {
            h.record(Duration::from_micros(us));
        }
        for (q, exact) in [(0.5, 5_000.0), (0.99, 9_900.0), (1.0, 10_000.0)] {
            let got = h.quantile(q).as_secs_f64() * 1e6;
            assert!(got >= exact && got <= exact * (1.0 + 1.0 / 64.0) + 1e-3, "q {q}: {got} vs {exact}");
        }
        assert_eq!(h.max(), Duration::from_micros(10_000));
        assert_eq!(h.count(), 10_000);
        // Small values are exact; buckets are ordered and contiguous.
        for v in 0..200_000u64 {
            let b = Histogram::bucket(v);
            assert!(Histogram::upper(b) >= v, "{v} above its bucket's upper bound");
            if b > 0 {
                assert!(Histogram::upper(b - 1) < v, "{v} belongs to an earlier bucket");
            }
        }
        let mut other = Histogram::default();
        other.record(Duration::from_secs(3));
        h.merge(&other);
        assert_eq!((h.count(), h.max()), (10_001, Duration::from_secs(3)));
        assert_eq!(Histogram::default().quantile(0.5), Duration::ZERO);
    }
}
