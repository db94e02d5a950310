//! The sensor health check and what the operator does with it: recapture a pose, leave a
//! sensor, channel or pose out of the next fit. The report keeps the fit it was checked
//! against, so a later fit marks it stale instead of being plotted with it.

use std::sync::Arc;

use super::Workbench;
use crate::results::{Basis, HealthRecord, Stamped};
use crate::settings::View;
use crate::state::StepFlag;
use crate::tasks::{Running, Task};
use magcal_core::exclusions::{ExclusionTarget, SuggestedExclusion};

impl Workbench {
    pub(super) fn start_health(&mut self) {
        let wake = self.wake();
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            s.messages.warn("open a session before checking its health");
            return;
        };
        if active.tasks.health.is_some() {
            return;
        }
        let rig = active.session.rig.clone();
        let fixture = active.session.protocol.fixture.clone();
        let captures = active.session.effective_captures();
        let fit = active.results.fit.as_ref().map(|f| f.value.clone());
        // The report names the fit, so the screen can tell when a later fit became active.
        // The core names the checked fit from its base name and frame; the record keeps the
        // whole name, which the screen compares with the active fit's.
        let base_name = crate::views::health::fit_base_name(active).unwrap_or_default();
        let fit_name = crate::views::health::fit_name(active);
        let basis = active.results.basis();
        // The check itself cannot be stopped part-way; a dropped task's result is discarded.
        let work = move |_: &crate::tasks::TaskCtx<()>| {
            let checked = fit.as_ref().map(|f| f.health_fit(&captures, &base_name));
            let mut report = magcal_core::health::assess(
                &rig,
                &captures,
                checked.as_ref(),
                &magcal_core::health::Thresholds::default(),
            )
            .map_err(|e| anyhow::Error::new(e).context("health check"))?;
            report.use_fixture_words(&fixture);
            Ok(HealthRecord {
                report,
                calibration: fit.and_then(|f| f.result.as_ref().map(Arc::clone)),
                fit_name,
            })
        };
        match Task::spawn("health-check", 1, wake, work) {
            Ok(task) => active.tasks.health = Some(Running { task, basis }),
            Err(e) => s.messages.error(format!("{e:#}")),
        }
    }

    pub(super) fn health_finished(&mut self, result: anyhow::Result<HealthRecord>, basis: Basis) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        let record = match result {
            Ok(record) => record,
            Err(e) => {
                s.messages.error(format!("health check failed: {e:#}"));
                return;
            }
        };
        let report = &record.report;
        let (sensors, poses) = report.counts();
        s.messages.info(format!(
            "health: {} sensors ok, {} warn, {} fail; {} poses flagged",
            sensors.ok,
            sensors.warn,
            sensors.fail,
            poses.warn + poses.fail
        ));
        // Mark flagged poses in the protocol list; recapturing the step clears the mark.
        let steps = active.session.pose_steps();
        for pose in report
            .poses
            .iter()
            .filter(|p| p.status != magcal_core::health::Severity::Ok)
        {
            let Some(Some(step)) = steps.get(pose.index).copied() else {
                continue;
            };
            if let Some(flags) = active.flags.get_mut(step) {
                flags.retain(|f| !matches!(f, StepFlag::HealthOutlier { .. }));
                flags.push(StepFlag::HealthOutlier {
                    message: pose.message.clone(),
                });
            }
        }
        active.results.health = Some(Stamped {
            value: record,
            basis,
        });
    }

    /// Goes to the protocol step of health-report pose `pose_index` to capture it again.
    pub(super) fn recapture_pose(&mut self, pose_index: usize) {
        let s = &mut self.state;
        let step = s
            .session
            .as_ref()
            .and_then(|a| a.session.pose_steps().get(pose_index).copied())
            .flatten();
        match step {
            Some(step) => {
                s.view = View::Protocol;
                self.goto_step(step);
            }
            None => s.messages.warn(format!(
                "pose {pose_index} is not a protocol step of this session; nothing to recapture"
            )),
        }
    }

    /// Leaves `target` out of the next fit (and of localization); the fit is then stale.
    pub(super) fn exclude(&mut self, target: ExclusionTarget, reason: String) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        let mut exclusions = active.session.exclusions().clone();
        if exclusions.items.iter().any(|e| e.target == target) {
            return;
        }
        let what = magcal_core::exclusions::describe_target(&target, &active.session.rig);
        s.messages
            .info(format!("{what} will be left out of the next fit: {reason}"));
        exclusions.items.push(SuggestedExclusion { target, reason });
        set_exclusions(active, exclusions, &mut s.messages);
    }

    pub(super) fn clear_exclusions(&mut self) {
        let s = &mut self.state;
        let Some(active) = &mut s.session else {
            return;
        };
        s.messages
            .info("exclusions cleared: the next fit uses everything");
        set_exclusions(active, Default::default(), &mut s.messages);
    }
}

/// The session keeps (and saves) its exclusions; the fit is stale once they change.
fn set_exclusions(
    active: &mut crate::state::ActiveSession,
    exclusions: magcal_core::exclusions::SuggestedExclusions,
    messages: &mut crate::state::Messages,
) {
    if let Err(e) = active.session.set_exclusions(exclusions) {
        let e = anyhow::Error::new(e);
        messages.error(format!("cannot save the exclusions: {e:#}"));
    }
    active.results.captures_changed();
    super::fit_commands::note_fit_changes(active);
}
