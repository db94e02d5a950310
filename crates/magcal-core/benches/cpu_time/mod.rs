//! A criterion measurement of the benchmarking thread's CPU time
//! (`clock_gettime(CLOCK_THREAD_CPUTIME_ID)`), so that a figure taken while other work shares
//! the cores is the time the code itself ran, not the wall time it waited for a core. The
//! fits and fixes benched are single-threaded, so the thread's time is all of their time.
//! The benches that use it say so in their module comment, and criterion's output shows the
//! unit as "ms CPU"; the README's table (tools/perf_table.py) says which measurement it lists.

use std::time::Duration;

use criterion::Throughput;
use criterion::measurement::{Measurement, ValueFormatter};

/// CPU time of the calling thread, in nanoseconds.
#[derive(Clone, Copy, Debug, Default)]
pub struct ThreadCpuTime;

/// The thread's CPU clock now. The clock exists on every Linux since 2.6.12; a failure to
/// read it would make every figure a lie, so it stops the bench.
fn thread_cpu_now() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID) failed");
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

impl Measurement for ThreadCpuTime {
    type Intermediate = Duration;
    type Value = Duration;

    fn start(&self) -> Duration {
        thread_cpu_now()
    }

    fn end(&self, start: Duration) -> Duration {
        thread_cpu_now().saturating_sub(start)
    }

    fn add(&self, a: &Duration, b: &Duration) -> Duration {
        *a + *b
    }

    fn zero(&self) -> Duration {
        Duration::ZERO
    }

    fn to_f64(&self, value: &Duration) -> f64 {
        value.as_nanos() as f64
    }

    fn formatter(&self) -> &dyn ValueFormatter {
        &CpuFormatter
    }
}

/// Nanoseconds of CPU shown as criterion shows wall time, with "CPU" after the unit so that
/// a reader of the bench's output cannot take one for the other.
struct CpuFormatter;

impl CpuFormatter {
    fn unit(typical_ns: f64) -> (f64, &'static str) {
        if typical_ns < 1e3 {
            (1.0, "ns CPU")
        } else if typical_ns < 1e6 {
            (1e3, "µs CPU")
        } else if typical_ns < 1e9 {
            (1e6, "ms CPU")
        } else {
            (1e9, "s CPU")
        }
    }
}

impl ValueFormatter for CpuFormatter {
    fn scale_values(&self, typical_ns: f64, values: &mut [f64]) -> &'static str {
        let (divisor, unit) = Self::unit(typical_ns);
        for v in values {
            *v /= divisor;
        }
        unit
    }

    fn scale_throughputs(
        &self,
        _typical_ns: f64,
        throughput: &Throughput,
        values: &mut [f64],
    ) -> &'static str {
        let (count, unit) = match *throughput {
            Throughput::Elements(n) => (n as f64, "elem/s CPU"),
            Throughput::Bytes(n) | Throughput::BytesDecimal(n) => (n as f64, "B/s CPU"),
            Throughput::Bits(n) => (n as f64, "b/s CPU"),
            Throughput::ElementsAndBytes { elements, .. } => (elements as f64, "elem/s CPU"),
        };
        for v in values {
            *v = count * 1e9 / *v;
        }
        unit
    }

    /// Criterion's files (estimates.json) keep nanoseconds, as for wall time, so that
    /// tools/perf_table.py reads either.
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

/// Criterion measuring the thread's CPU time (`criterion_group!`'s `config`, which applies
/// the command line's options).
pub fn criterion() -> criterion::Criterion<ThreadCpuTime> {
    criterion::Criterion::default().with_measurement(ThreadCpuTime)
}
