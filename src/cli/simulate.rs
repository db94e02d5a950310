//! `magcal simulate`: a complete session recorded on the virtual rig, plus its truth.

use crate::cli::output::outln;
use std::path::PathBuf;

use anyhow::Context as _;
use magcal_core::protocol::{Protocol, StepKind};
use magcal_core::rig::Rig;
use magcal_core::session::SessionMeta;
use magcal_core::simulator::SimConfig;

/// Simulate a whole calibration session (baseline, every protocol pose, held-out tests).
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Rig file (default: the built-in wearable-32).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Protocol file (default: the built-in paper protocol, 99 poses).
    #[arg(long)]
    pub protocol: Option<PathBuf>,
    /// Seed of the simulated truth and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Inject the standard faults: a dead channel (sensor 5 y), a noisy sensor (12), a
    /// saturated sensor (20) and one pose misplaced by 2 cm (pose index 40).
    #[arg(long)]
    pub faults: bool,
    /// Held-out `test` captures at random poses in the working volume (0 … 10000).
    #[arg(long, default_value_t = 33,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=10_000))]
    pub test_poses: usize,
    /// Frames averaged per capture, 1 … 100000 (default: the protocol's).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub frames: Option<u32>,
    /// What a real bench adds to the textbook: offsets that drift (0.3 µT warm-up over 10 min,
    /// 0.2 µT/h), a magnet magnetised 2° off its axis, a fixture placing it within 1 mm and 1°.
    /// The flags below override its parts.
    #[arg(long)]
    pub real_bench: bool,
    /// σ of each channel's offset warm-up drift, µT (0 … 100; 0: none).
    #[arg(long, value_parser = |t: &str| super::bounds::number_in(t, 0.0, 100.0))]
    pub drift_ut: Option<f64>,
    /// The magnet's magnetisation offset from its geometric axis, degrees (0 … 20).
    #[arg(long, value_parser = |t: &str| super::bounds::number_in(t, 0.0, 20.0))]
    pub magnet_axis_deg: Option<f64>,
    /// The fixture's placement scatter, mm per axis (0 … 50).
    #[arg(long, value_parser = |t: &str| super::bounds::number_in(t, 0.0, 50.0))]
    pub placement_mm: Option<f64>,
    /// The fixture's placement tilt, degrees RMS (0 … 45).
    #[arg(long, value_parser = |t: &str| super::bounds::number_in(t, 0.0, 45.0))]
    pub placement_deg: Option<f64>,
    /// Record a freehand session instead (SPEC §5.2): a baseline, S seconds of the magnet moved
    /// by hand along a smooth random path through the rig's working volume (the frames kept as
    /// the built-in freehand protocol keeps them), the held-out tests, a closing baseline.
    #[arg(long, value_name = "S", conflicts_with_all = ["protocol", "frames"],
          value_parser = |t: &str| super::bounds::number_in(t, 1.0, 86_400.0))]
    pub freehand: Option<f64>,
    /// With --freehand: N anchor poses (0 … 100) placed on the platform after the opening
    /// baseline, with the placement scatter, spread over the rig's working volume; at least 3
    /// fix a freehand fit's frame (`magcal fit --frame anchors`, SPEC §6.2).
    #[arg(long, value_name = "N", requires = "freehand", default_value_t = 0,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=100))]
    pub anchors: usize,
    /// Output session folder: new, or an empty folder (built under a temporary name beside it,
    /// `.NAME.partial-PID`, and renamed to it at the end).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let rig = Rig::load_or_default(args.rig.as_deref())?;
    let protocol = Protocol::load_or_default(args.protocol.as_deref())?;
    let mut config = SimConfig {
        seed: args.seed,
        test_poses: args.test_poses,
        frames_per_step: args.frames,
        ..SimConfig::default()
    };
    if args.faults {
        config = config.with_standard_faults();
    }
    if args.real_bench {
        config = config.real_bench();
    }
    if let Some(ut) = args.drift_ut {
        config.drift.warmup_sigma_ut = ut;
    }
    if let Some(deg) = args.magnet_axis_deg {
        // Along the same holder direction as the real bench's offset (x 0.8, y −0.6).
        let rad = deg.to_radians().tan();
        config.magnet_axis_tilt_rad = [0.8 * rad, -0.6 * rad];
    }
    if let Some(mm) = args.placement_mm {
        config.placement_sigma_m = mm * 1e-3;
    }
    if let Some(deg) = args.placement_deg {
        config.placement_sigma_rad = deg.to_radians();
    }
    if let Some(seconds) = args.freehand {
        return run_freehand(&args, &rig, &config, seconds);
    }
    let meta = SessionMeta {
        name: args
            .out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "simulated".into()),
        operator: "magcal simulate".into(),
        notes: format!(
            "Simulated with seed {}{}{}; {} held-out test poses carry the true pose.",
            args.seed,
            if args.faults {
                " and the standard faults"
            } else {
                ""
            },
            if args.real_bench {
                ", on a real bench (drift, magnet axis, 1 mm / 1° fixture)"
            } else {
                ""
            },
            args.test_poses
        ),
        source: format!("simulator seed {}", args.seed),
        ..SessionMeta::default()
    };
    // Built under a temporary name beside --out and renamed at the end: a run cut short leaves
    // no half session, and of two runs on one --out the second fails instead of mixing rows.
    magcal_core::simulator::write_session(&args.out, &rig, &protocol, &config, meta)?;
    let count = |kind: StepKind| protocol.steps.iter().filter(|s| s.kind == kind).count();
    let protocol_tests = count(StepKind::Test);
    let tests = if protocol_tests > 0 {
        format!(
            "{protocol_tests} test poses of the protocol (nominal pose), {} at random (true pose)",
            args.test_poses
        )
    } else {
        format!("{} test poses", args.test_poses)
    };
    outln!(
        "wrote session {} ({} baselines, {} poses, {tests}) and truth.toml",
        args.out.display(),
        count(StepKind::Baseline),
        count(StepKind::Pose),
    )?;
    Ok(())
}

/// `--freehand S`: the session of a freehand recording on the virtual rig.
fn run_freehand(args: &Args, rig: &Rig, config: &SimConfig, seconds: f64) -> anyhow::Result<()> {
    use magcal_core::freehand_path::{
        FreehandPath, HAND_FREQUENCY_HZ, anchor_poses, simulate_freehand_with_anchors,
    };
    let volume = rig.working_volume(&[]).0;
    let settings = magcal_core::protocol::FreehandSettings {
        duration_s: seconds,
        ..magcal_core::protocol::FreehandSettings::default()
    };
    // Anchors: placed like the baselines are captured, with their frames.
    let baseline_frames = magcal_core::protocol::Protocol::freehand(settings)?.baseline_frames;
    let protocol = magcal_core::protocol::Protocol::freehand_with_anchors(
        settings,
        &anchor_poses(&volume, args.anchors),
        baseline_frames,
    )?;
    let settings = protocol
        .freehand
        .context("the freehand protocol has no freehand settings")?;
    let path = FreehandPath::random(&volume, args.seed, HAND_FREQUENCY_HZ);
    let simulated = simulate_freehand_with_anchors(
        rig,
        config,
        &settings,
        protocol.baseline_frames,
        &path,
        &protocol.steps,
        None,
    )?;
    let meta = SessionMeta {
        name: args
            .out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "simulated freehand".into()),
        operator: "magcal simulate".into(),
        notes: format!(
            "Simulated freehand recording of {seconds} s with seed {}; {} held-out test poses \
             carry the true pose.",
            args.seed, config.test_poses
        ),
        source: format!("simulator seed {}", args.seed),
        ..SessionMeta::default()
    };
    magcal_core::simulator::write_simulated(
        &args.out,
        meta,
        rig,
        &protocol,
        config,
        &simulated.captures,
        &simulated.steps(&protocol),
        &simulated.truth,
    )?;
    outln!(
        "wrote session {} (freehand {seconds} s: {} frames kept of {}, {} blurred; {} anchor \
         poses; {} test poses) and truth.toml",
        args.out.display(),
        simulated.stats.kept,
        simulated.stats.frames,
        simulated.stats.blurred,
        args.anchors,
        config.test_poses
    )?;
    Ok(())
}
