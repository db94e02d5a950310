//! Export and tracking: the bundle of the active fit, the report (a task, made from the
//! results that are current), and live localization with the fit or a loaded bundle.

use std::path::Path;
use std::time::Instant;

use super::Workbench;
use crate::command::Command;
use crate::results::{Basis, Stamped};
use crate::settings::View;
use crate::tasks::{ReportOutcome, Running, Task};
use crate::tracker::Tracker;
use magcal_core::bundle::CalibrationBundle;
use magcal_core::locating_array::LocatingArray;
use magcal_report::{ReportData, ReportOptions, ReportSource, write_data};

impl Workbench {
    pub(super) fn save_bundle(&mut self, path: &Path) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            s.messages
                .warn("no calibration to save: open a session and fit it");
            return;
        };
        let Some(fit) = &active.results.fit else {
            s.messages.warn("no calibration to save: run the fit first");
            return;
        };
        match fit.value.bundle.save(path) {
            Ok(()) => {
                s.messages
                    .info(format!("bundle saved to {}", path.display()));
                let basis = active.results.basis();
                active.results.exported.push(Stamped {
                    value: ("calibration bundle".into(), path.to_path_buf()),
                    basis,
                });
            }
            Err(e) => s.messages.error(format!("{:#}", anyhow::Error::new(e))),
        }
    }

    /// Writes the report of the active fit, one self-contained HTML file (`magcal_report`, as
    /// `magcal report` does), on a task: the evaluation, cross-validation and Cramér–Rao map
    /// are computed there for this fit, so the report never mixes in stale results.
    pub(super) fn start_report(&mut self, path: &Path) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            s.messages
                .warn("no calibration to report: open a session and fit it");
            return;
        };
        if active.tasks.report.is_some() {
            return;
        }
        let results = &active.results;
        let Some(fit) = &results.fit else {
            s.messages
                .warn("no calibration to report: run the fit first");
            return;
        };
        let out = if path.extension().is_some_and(|e| e == "html") {
            path.to_path_buf()
        } else {
            path.with_extension("html")
        };
        let label = magcal_report::bundle_label(&active.session, &fit.value.bundle, None);
        let source = match ReportSource::new(&active.session, &fit.value.bundle, &label) {
            Ok(source) => source,
            Err(e) => {
                s.messages.error(format!("report not written: {e:#}"));
                return;
            }
        };
        let mut options = ReportOptions {
            fit_options: Some(fit.value.options.clone()),
            ..ReportOptions::default()
        };
        if let Some(result) = &fit.value.result {
            options.history = result.history.clone();
            options.history_note = "this fit, as it ran in the workbench".into();
        }
        let basis = results.basis();
        let work = move |ctx: &crate::tasks::TaskCtx<()>| -> anyhow::Result<ReportOutcome> {
            let stop = || ctx.is_cancelled();
            let Some(data) = ReportData::compute_until(source, options, &stop)? else {
                anyhow::bail!("cancelled");
            };
            let summary = write_data(&data, &out)?;
            let notes = (!summary.notes.is_empty()).then(|| summary.notes.join("; "));
            Ok((vec![summary.path], notes))
        };
        match Task::spawn("report-writer", 1, wake, work) {
            Ok(task) => active.tasks.report = Some(Running { task, basis }),
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn report_finished(
        &mut self,
        result: anyhow::Result<ReportOutcome>,
        basis: Basis,
        seconds: f64,
    ) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        match result {
            Ok((files, figure_error)) => {
                for f in &files {
                    s.messages.info(format!(
                        "report written to {} in {seconds:.1} s",
                        f.display()
                    ));
                }
                if let Some(e) = figure_error {
                    s.messages.warn(format!("report: {e}"));
                }
                for f in files {
                    let what = f
                        .extension()
                        .map(|e| format!("report {}", e.to_string_lossy()))
                        .unwrap_or_else(|| "report".into());
                    active.results.exported.push(Stamped {
                        value: (what, f),
                        basis,
                    });
                }
            }
            Err(e) => s.messages.error(format!("report not written: {e:#}")),
        }
    }

    pub(super) fn track_with_calibration(&mut self) {
        let s = &self.state;
        let Some(active) = &s.session else {
            self.state
                .messages
                .warn("open a session and fit it before tracking");
            return;
        };
        let Some(fit) = &active.results.fit else {
            self.state.messages.warn("fit the session before tracking");
            return;
        };
        let label = format!(
            "{} fit of session {}",
            fit.value.method_name(),
            active.session.meta.name
        );
        // The fit's bundle on the session's rig: what `magcal track --bundle` would use once the
        // bundle is saved.
        let array =
            LocatingArray::from_bundle(&fit.value.bundle, Some(&active.session.rig), &label);
        match array {
            Ok(array) => self.start_tracker(label, &array),
            Err(e) => self
                .state
                .messages
                .error(format!("{:#}", anyhow::Error::new(e))),
        }
    }

    pub(super) fn stop_tracking(&mut self) {
        if self.state.tracker.take().is_some() {
            self.state.messages.info("tracking stopped");
        }
    }

    /// Publishes the tracker's fixes as UDP datagrams to `address` (`IP:port`), or stops.
    pub(super) fn publish_fixes(&mut self, address: Option<&str>) {
        let s = &mut self.state;
        let Some(tracker) = &mut s.tracker else {
            s.messages.warn("start tracking before publishing fixes");
            return;
        };
        let Some(text) = address else {
            tracker.publish(None);
            s.messages.info("stopped publishing fixes");
            return;
        };
        // An IP address only: resolving a host name could block the UI thread.
        match text.trim().parse::<std::net::SocketAddr>() {
            Ok(to) => {
                tracker.publish(Some(to));
                s.messages.info(format!(
                    "publishing every fix as a JSON-line UDP datagram to {to}"
                ));
            }
            Err(_) => s.messages.warn(format!(
                "publish: `{}` is not an address to send to (IP:port, e.g. 127.0.0.1:9870)",
                magcal_core::toml_error::truncate_chars(text, 80)
            )),
        }
    }

    /// Tracks with `array`, made as `magcal track` makes its tracker
    /// ([`magcal_core::locating_array::LocatingArray::tracker`]).
    fn start_tracker(&mut self, label: String, array: &LocatingArray) {
        let wake = self.wake();
        let s = &mut self.state;
        s.tracker = None;
        match Tracker::start(label.clone(), array, move || wake()) {
            Ok(t) => {
                s.messages.info(format!("tracking with {label}"));
                s.tracker = Some(t);
                s.view = View::Track;
                if s.source.is_none() {
                    self.commands
                        .push(Command::Connect(s.persisted.new_session.source.clone()));
                }
            }
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn poll_tracker(&mut self) {
        let s = &mut self.state;
        let Some(tracker) = &mut s.tracker else {
            return;
        };
        let now = Instant::now();
        if let Some(acq) = &s.source
            && !acq.last_batch.is_empty()
        {
            let source_name = acq.choice.describe();
            for frame in &acq.last_batch {
                tracker.offer(frame, &source_name, now);
            }
        }
        tracker.poll(now);
    }

    pub(super) fn load_bundle(&mut self, path: &Path) {
        // The array of `magcal track --bundle PATH [--rig R]`, R being the open session's rig:
        // a bundle of another rig is refused, naming the ids.
        let rig = self.state.session.as_ref().map(|a| &a.session.rig);
        let loaded = CalibrationBundle::load(path)
            .and_then(|b| LocatingArray::from_bundle(&b, rig, &path.display().to_string()));
        match loaded {
            Ok(array) => self.start_tracker(format!("bundle {}", path.display()), &array),
            Err(e) => self
                .state
                .messages
                .error(format!("{:#}", anyhow::Error::new(e))),
        }
    }
}
