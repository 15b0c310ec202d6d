//! Percentiles, one rule for the whole project (nearest rank: the smallest
//! sample with at least p % of the samples at or below it), and rolling
//! windows of them for the loop's health (jitter, inference latency).

use std::collections::VecDeque;

/// The last `cap` samples, in milliseconds.
#[derive(Clone, Debug)]
pub struct Rolling {
    cap: usize,
    samples: VecDeque<f64>,
}

impl Rolling {
    pub fn new(cap: usize) -> Self {
        Self { cap: cap.max(1), samples: VecDeque::with_capacity(cap.max(1)) }
    }

    pub fn push(&mut self, v: f64) {
        if self.samples.len() == self.cap {
            self.samples.pop_front();
        }
        self.samples.push_back(v);
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Percentiles (0..=100) of the samples held, nearest rank; 0 when empty.
    pub fn percentiles<const N: usize>(&self, ps: [f64; N]) -> [f64; N] {
        percentiles(self.samples.iter().copied().collect(), ps)
    }
}

/// The median by the same rule (the lower middle of an even count).
pub fn median(v: &[f64]) -> f64 {
    let [m] = percentiles(v.to_vec(), [50.0]);
    m
}

/// Nearest-rank percentiles of `v` (0 when empty).
pub fn percentiles<const N: usize>(mut v: Vec<f64>, ps: [f64; N]) -> [f64; N] {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return [0.0; N];
    }
    v.sort_by(|a, b| a.total_cmp(b));
    ps.map(|p| {
        let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
        v[rank.clamp(1, v.len()) - 1]
    })
}

/// Pages this process has faulted in without I/O so far (fresh memory
/// touched for the first time): a hot path that reuses its buffers adds none.
pub fn minor_page_faults() -> u64 {
    // SAFETY: getrusage writes the struct it is given; zeroed is a valid rusage.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    u.ru_minflt.max(0) as u64
}

/// The CPU's model name and the vector extensions that decide its speed
/// (from /proc/cpuinfo; "unknown CPU" elsewhere), for benchmark reports.
pub fn cpu_description() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| info.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string());
    let model = field("model name").unwrap_or_else(|| "unknown CPU".into());
    let flags = field("flags").unwrap_or_default();
    let have: Vec<&str> = ["avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8"].into_iter().filter(|f| flags.split_whitespace().any(|g| g == *f)).collect();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{model}, {cores} cores, {}", if have.is_empty() { "no AVX2".to_string() } else { have.join(" ") })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentiles(v, [50.0, 99.0, 100.0]), [50.0, 99.0, 100.0]);
        assert_eq!(percentiles(Vec::new(), [50.0]), [0.0]);
        let mut r = Rolling::new(3);
        for x in [9.0, 1.0, 2.0, 3.0] {
            r.push(x);
        }
        assert_eq!(r.percentiles([100.0]), [3.0], "the oldest sample left");
    }
}
