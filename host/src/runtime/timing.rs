//! Per-module timing of the loop and its deadline misses: wall-clock cost of each stage per tick (what the CPU spent,
//! in simulation too), and how many ticks ended after their slot on the loop's own clock.

use std::collections::BTreeMap;
use std::time::Instant;

/// One module's figures since the last report.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ModuleStats {
    pub calls: u64,
    pub mean_us: f64,
    pub max_us: f64,
    #[serde(skip)]
    sum_us: f64,
}

/// The loop's stage timers.
#[derive(Debug, Default)]
pub struct Timing {
    modules: BTreeMap<&'static str, ModuleStats>,
    total: BTreeMap<&'static str, ModuleStats>,
    pub deadline_misses: u64,
    pub ticks: u64,
}

/// One report: per-module figures since the last one and the counters since the start.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TimingReport {
    pub t: f64,
    pub ticks: u64,
    pub deadline_misses: u64,
    pub modules: BTreeMap<&'static str, ModuleStats>,
}

impl Timing {
    /// Times `f` as module `name`.
    pub fn time<R>(&mut self, name: &'static str, f: impl FnOnce() -> R) -> R {
        let t0 = Instant::now();
        let r = f();
        self.record(name, t0.elapsed().as_secs_f64() * 1e6);
        r
    }

    pub fn record(&mut self, name: &'static str, us: f64) {
        for m in [self.modules.entry(name).or_default(), self.total.entry(name).or_default()] {
            m.calls += 1;
            m.sum_us += us;
            m.max_us = m.max_us.max(us);
            m.mean_us = m.sum_us / m.calls as f64;
        }
    }

    /// The figures since the last report, which restarts them.
    pub fn report(&mut self, t: f64) -> TimingReport {
        let modules = std::mem::take(&mut self.modules);
        TimingReport { t, ticks: self.ticks, deadline_misses: self.deadline_misses, modules }
    }

    /// The figures of the whole run.
    pub fn totals(&self) -> BTreeMap<&'static str, ModuleStats> {
        self.total.clone()
    }
}
