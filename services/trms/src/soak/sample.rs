//! What a long run must not accumulate: each service's open file descriptors and resident
//! memory, and the stack's entries in shared memory, sampled every [`EVERY`] while it runs.
//! A restarted service starts from scratch, so the figures are per service, not per pid.

use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};
use trms_contract::run::{Pids, PIDS_FILE};
use trms_contract::topic::ServiceId;

pub const EVERY: Duration = Duration::from_secs(5);

#[derive(Debug, Clone, Serialize)]
pub struct Sample {
    pub at_s: f64,
    pub service: ServiceId,
    pub fds: u64,
    pub rss_kb: u64,
}

pub struct Sampler {
    start: Instant,
    last: Option<Instant>,
    prefix: String,
    pub samples: Vec<Sample>,
    /// (seconds, entries in /dev/shm and iceoryx2's root carrying the stack's prefix).
    pub shm: Vec<(f64, u64)>,
}

fn fds(pid: u32) -> Option<u64> {
    Some(std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64)
}

fn rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Entries carrying `prefix` in /dev/shm and under iceoryx2's root (recursively one level).
pub fn shm_entries(prefix: &str, root: &Path) -> u64 {
    let count = |d: &Path| {
        std::fs::read_dir(d).map_or(0, |rd| {
            rd.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
                .count() as u64
        })
    };
    let mut n = count(Path::new("/dev/shm")) + count(root);
    for sub in ["services", "nodes"] {
        n += count(&root.join(sub));
    }
    if let Ok(rd) = std::fs::read_dir(root.join("nodes")) {
        n += rd.flatten().map(|d| count(&d.path())).sum::<u64>();
    }
    n
}

impl Sampler {
    pub fn new(prefix: String) -> Self {
        Self {
            start: Instant::now(),
            last: None,
            prefix,
            samples: Vec::new(),
            shm: Vec::new(),
        }
    }

    pub fn tick(&mut self, run: &Path) {
        if self.last.is_some_and(|t| t.elapsed() < EVERY) {
            return;
        }
        self.last = Some(Instant::now());
        let at_s = self.start.elapsed().as_secs_f64();
        let pids: Pids =
            trms_contract::summary::read_json(&run.join(PIDS_FILE)).unwrap_or_default();
        for (service, pid) in pids {
            if let (Some(fds), Some(rss_kb)) = (fds(pid), rss_kb(pid)) {
                self.samples.push(Sample {
                    at_s,
                    service,
                    fds,
                    rss_kb,
                });
            }
        }
        let root = std::path::PathBuf::from("/tmp/iceoryx2");
        self.shm.push((at_s, shm_entries(&self.prefix, &root)));
    }
}

/// How much a figure grew over the run: the median of its last fifth minus the median of its
/// first fifth (after the first minute's warm-up where the run is long enough), worst service.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Growth {
    pub fds: i64,
    pub rss_kb: i64,
    pub shm_entries: i64,
}

fn median(mut v: Vec<u64>) -> Option<u64> {
    v.sort_unstable();
    v.get(v.len() / 2).copied()
}

/// A sampled figure over the run: (seconds since the start, value).
type Series = Vec<(f64, u64)>;

fn growth_of(series: &[(f64, u64)]) -> i64 {
    if series.len() < 4 {
        return 0;
    }
    let end = series.last().map_or(0.0, |s| s.0);
    let skip = if end > 300.0 { 60.0 } else { 0.0 };
    let kept: Vec<&(f64, u64)> = series.iter().filter(|s| s.0 >= skip).collect();
    let fifth = (kept.len() / 5).max(1);
    let first = median(kept[..fifth].iter().map(|s| s.1).collect());
    let last = median(kept[kept.len() - fifth..].iter().map(|s| s.1).collect());
    match (first, last) {
        (Some(a), Some(b)) => b as i64 - a as i64,
        _ => 0,
    }
}

impl Sampler {
    pub fn growth(&self) -> Growth {
        let mut by: BTreeMap<ServiceId, (Series, Series)> = BTreeMap::new();
        for s in &self.samples {
            let e = by.entry(s.service).or_default();
            e.0.push((s.at_s, s.fds));
            e.1.push((s.at_s, s.rss_kb));
        }
        Growth {
            fds: by.values().map(|v| growth_of(&v.0)).max().unwrap_or(0),
            rss_kb: by.values().map(|v| growth_of(&v.1)).max().unwrap_or(0),
            shm_entries: growth_of(&self.shm),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn growth_compares_the_last_fifth_with_the_first() {
        let flat: Vec<(f64, u64)> = (0..50).map(|i| (i as f64 * 5.0, 100 + i % 3)).collect();
        assert!(growth_of(&flat).abs() <= 2);
        let leak: Vec<(f64, u64)> = (0..50).map(|i| (i as f64 * 5.0, 100 + 10 * i)).collect();
        assert!(growth_of(&leak) > 300);
        assert_eq!(growth_of(&flat[..2]), 0, "too few samples to say");
    }
}
