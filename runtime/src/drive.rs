//! `runtime drive`: runs a split through `runtime sim` and `runtime daemon`, each its own process
//! (the current executable with those subcommands), over iceoryx2, and scores the simulated
//! robot's final poses like `runtime eval`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::dataset::split_episodes;
use crate::ipc::{self, *};
use crate::model::Manifest;
use crate::pose::Pose;
use crate::probe::percentile;
use crate::sail::Sail;
use crate::world::{position_success, success, Action, Split};

/// A child process that is sent SIGTERM (then killed) when dropped.
pub struct Proc {
    pub child: Child,
    pub what: String,
}

impl Proc {
    pub fn spawn(what: &str, args: &[String], log: Option<&Path>) -> Result<Proc> {
        let exe = std::env::current_exe().context("current executable")?;
        Proc::spawn_exe(&exe, what, args, log)
    }

    pub fn spawn_exe(exe: &Path, what: &str, args: &[String], log: Option<&Path>) -> Result<Proc> {
        let mut cmd = Command::new(exe);
        cmd.args(args).stdin(Stdio::null()).stdout(Stdio::null());
        match log {
            Some(p) => {
                let f = std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?;
                cmd.stderr(f);
            }
            None => {
                cmd.stderr(Stdio::inherit());
            }
        }
        let child = cmd.spawn().with_context(|| format!("cannot start {what} ({})", exe.display()))?;
        Ok(Proc { child, what: what.to_string() })
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }

    /// SIGTERM, then waits up to `timeout` for a clean exit (SIGKILL after). Returns the exit status.
    pub fn terminate(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        if let Ok(Some(s)) = self.child.try_wait() {
            return Some(s);
        }
        self.signal(libc::SIGTERM);
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        self.child.wait().ok()
    }

    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.terminate(Duration::from_secs(5));
    }
}

#[derive(Clone, Debug)]
pub struct DriveOptions {
    pub sail: PathBuf,
    pub model: PathBuf,
    pub map: String,
    pub split: Split,
    pub beam: Option<usize>,
    pub atlas: Option<PathBuf>,
    pub heldout: Option<String>,
    pub limit: Option<usize>,
    pub robot: Option<String>,
    /// Where the daemon's and sim's logs go.
    pub logs: PathBuf,
    pub progress: bool,
    /// Paragraphs of the split instead of single sentences: each paragraph's whole text is one
    /// instruction, which the daemon splits (the splitter segmentation of `eval --paragraphs`).
    pub paragraphs: bool,
    /// The daemon's busy-wait for the next frame set (`daemon --spin-us`).
    pub spin: Duration,
}

#[derive(Clone, Debug, Serialize)]
pub struct DriveEpisode {
    pub id: String,
    pub start: Pose,
    pub goal: Pose,
    pub actions: Vec<Action>,
    pub final_pose: Pose,
    pub success: bool,
    pub position_success: bool,
    /// Whether the daemon finished the instruction (STOP or max steps) rather than dropping it.
    pub finished: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct DriveReport {
    pub model: String,
    pub map: String,
    pub split: Split,
    pub beam: usize,
    pub episodes_run: usize,
    pub success: f64,
    pub position_success: f64,
    pub step_p50_ms: f64,
    pub step_p99_ms: f64,
    pub handoff_p50_us: f64,
    pub handoff_p99_us: f64,
    pub wall_s: f64,
    pub counters: Counters,
    pub episodes: Vec<DriveEpisode>,
}

pub fn drive(opts: &DriveOptions) -> Result<DriveReport> {
    let t_start = Instant::now();
    let sail = Sail::load(&opts.sail)?;
    let map = sail.map(&opts.map)?.clone();
    let manifest = Manifest::load(&opts.model)?;
    let heldout = manifest.fold(opts.heldout.as_deref())?;
    // (id, text, start, goal) of each instruction sent.
    let mut episodes: Vec<(String, String, Pose, Pose)> = if opts.paragraphs {
        if map.name != heldout {
            bail!("--paragraphs runs the held-out map's paragraphs: fold {heldout}, not map {}", map.name);
        }
        crate::paragraph::split_paragraphs(&sail, heldout, opts.split)?.into_iter().map(|p| (p.id, p.text, p.start, p.goal)).collect()
    } else {
        split_episodes(&sail, heldout, opts.split)?.into_iter().filter(|e| e.map == map.name).map(|e| (e.id, e.text, e.start, e.goal)).collect()
    };
    if let Some(n) = opts.limit {
        episodes.truncate(n);
    }
    if episodes.is_empty() {
        bail!("the {:?} split of fold {heldout} has no episode on map {}", opts.split, map.name);
    }
    let beam = manifest.beam(opts.beam, true);
    let size = manifest.image.as_ref().map_or(64, |i| i.height as u32);
    let robot = opts.robot.clone().unwrap_or_else(|| format!("sailnav-drive-{}", std::process::id()));
    std::fs::create_dir_all(&opts.logs).with_context(|| format!("cannot create {}", opts.logs.display()))?;
    let sail_arg = opts.sail.display().to_string();
    let mut dargs = vec!["--sail".into(), sail_arg.clone(), "daemon".into(), "--model".into(), opts.model.display().to_string(), "--map".into(), map.name.into(), "--robot".into(), robot.clone(), "--beam".into(), beam.to_string()];
    if let Some(a) = &opts.atlas {
        dargs.extend(["--atlas".into(), a.display().to_string()]);
    }
    dargs.extend(["--spin-us".into(), opts.spin.as_micros().to_string()]);
    let sargs = vec!["--sail".into(), sail_arg, "sim".into(), "--map".into(), map.name.into(), "--robot".into(), robot.clone(), "--size".into(), size.to_string()];
    let op = Operator::new(&robot, &format!("sailnav-drive-{}", std::process::id()))?;
    let sim_client = {
        let svc = sim_service(&op.node, &op.names)?;
        let client = ctx(svc.client_builder().create(), "sim client")?;
        (svc, client)
    };
    let dlog = opts.logs.join(format!("{robot}-daemon.log"));
    let slog = opts.logs.join(format!("{robot}-sim.log"));
    let mut sim = Proc::spawn("sim", &sargs, Some(&slog))?;
    let mut daemon = Proc::spawn("daemon", &dargs, Some(&dlog))?;
    let wait = |p: &mut Proc, r: Result<()>, log: &Path| -> Result<()> {
        if let Err(e) = r {
            let tail = std::fs::read_to_string(log).unwrap_or_default();
            let alive = p.alive();
            bail!("{e:#}; {} alive: {alive}; its log {}:\n{tail}", p.what, log.display());
        }
        Ok(())
    };
    let r = wait_for_server(&op.node, &sim_client.0, Duration::from_secs(120), "the sim");
    wait(&mut sim, r, &slog)?;
    let r = op.wait_for_daemon(Duration::from_secs(300));
    wait(&mut daemon, r, &dlog)?;

    let bar = if opts.progress { indicatif::ProgressBar::new(episodes.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})").unwrap());
    bar.set_message(format!("drive {} {:?} beam {beam}", manifest.name, opts.split));
    let mut results = Vec::with_capacity(episodes.len());
    let (mut steps_ns, mut handoff_ns) = (Vec::new(), Vec::new());
    let mut seen = Vec::new();
    let mut acts = Vec::new();
    let mut counters = Counters::default();
    let t = Duration::from_secs(30);
    for (ep_id, ep_text, ep_start, ep_goal) in &episodes {
        let tp = SimRequest { op: SimOp::Teleport as u32, x: ep_start.x, y: ep_start.y, heading: ep_start.heading.degrees().into() };
        let r = ipc::call(&op.node, &sim_client.1, tp, t)?;
        if r.ok != 1 {
            bail!("the sim refused to teleport to {ep_start}");
        }
        let applied_before = r.actions_applied;
        seen.clear();
        acts.clear();
        op.drain_status(&mut seen)?;
        op.drain_actions(&mut acts)?;
        seen.clear();
        acts.clear();
        let resp = op.start(ep_text, Some(*ep_start), t)?;
        if resp.accepted != 1 {
            bail!("episode {ep_id}: the daemon rejected the instruction ({:?}): {}", resp.reject(), resp.message());
        }
        let id = resp.instruction_id;
        // Actions are drained while waiting: a paragraph has more actions than the subscriber
        // buffer (32) holds.
        let t_end = Instant::now();
        let end = loop {
            op.drain_actions(&mut acts)?;
            op.drain_status(&mut seen)?;
            if let Some(s) = seen.iter().find(|s| s.instruction_id == id && matches!(s.kind(), Some(StatusKind::Finished | StatusKind::Dropped))) {
                break *s;
            }
            if t_end.elapsed() > Duration::from_secs(600) {
                bail!("episode {ep_id}: no FINISHED or DROPPED within 600 s");
            }
            op.wait_for_daemon_output(Duration::from_millis(1)).ok();
        };
        counters = end.counters;
        // The final pose: once the sim has applied every action of this instruction.
        let t0 = Instant::now();
        let final_pose = loop {
            op.drain_actions(&mut acts)?;
            let mine = acts.iter().filter(|a| a.instruction_id == id).count() as u64;
            let r = ipc::call(&op.node, &sim_client.1, SimRequest { op: SimOp::Where as u32, ..Default::default() }, t)?;
            let done = acts.iter().any(|a| a.instruction_id == id && a.last == 1) || end.kind() == Some(StatusKind::Dropped);
            if (done && r.actions_applied >= applied_before + mine) || t0.elapsed() > Duration::from_secs(10) {
                break pose_of(r.x, r.y, r.heading)?;
            }
            op.node.wait(Duration::from_millis(1)).ok();
        };
        let mine: Vec<&ActionMsg> = acts.iter().filter(|a| a.instruction_id == id).collect();
        for a in &mine {
            steps_ns.push(a.latency_ns);
            handoff_ns.push(a.handoff_ns);
        }
        results.push(DriveEpisode {
            id: ep_id.clone(),
            start: *ep_start,
            goal: *ep_goal,
            actions: mine.iter().filter_map(|a| action_from_u32(a.action)).collect(),
            final_pose,
            success: success(final_pose, *ep_goal),
            position_success: position_success(final_pose, *ep_goal),
            finished: end.kind() == Some(StatusKind::Finished),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    drop(op);
    let ds = daemon.terminate(Duration::from_secs(10));
    let ss = sim.terminate(Duration::from_secs(10));
    if !ds.is_some_and(|s| s.success()) || !ss.is_some_and(|s| s.success()) {
        eprintln!("drive: daemon exit {ds:?}, sim exit {ss:?} (logs in {})", opts.logs.display());
    }
    steps_ns.sort_unstable();
    handoff_ns.sort_unstable();
    let n = results.len().max(1) as f64;
    Ok(DriveReport {
        model: manifest.name.clone(),
        map: map.name.to_string(),
        split: opts.split,
        beam,
        episodes_run: results.len(),
        success: 100.0 * results.iter().filter(|r| r.success).count() as f64 / n,
        position_success: 100.0 * results.iter().filter(|r| r.position_success).count() as f64 / n,
        step_p50_ms: percentile(&steps_ns, 0.5) as f64 / 1e6,
        step_p99_ms: percentile(&steps_ns, 0.99) as f64 / 1e6,
        handoff_p50_us: percentile(&handoff_ns, 0.5) as f64 / 1e3,
        handoff_p99_us: percentile(&handoff_ns, 0.99) as f64 / 1e3,
        wall_s: t_start.elapsed().as_secs_f64(),
        counters,
        episodes: results,
    })
}

impl std::fmt::Display for DriveReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        writeln!(
            f,
            "drive {} on {} {:?} ({} episodes, beam {}, sim + daemon over iceoryx2): success {:.2} %, position only {:.2} %; step p50 {:.2} ms, p99 {:.2} ms; handoff p50 {:.1} us, p99 {:.1} us; {} frame sets rejected; {:.1} s",
            r.model, r.map, r.split, r.episodes_run, r.beam, r.success, r.position_success, r.step_p50_ms, r.step_p99_ms, r.handoff_p50_us, r.handoff_p99_us, r.counters.rejected(), r.wall_s
        )
    }
}

/// An episode (or paragraph) that drive and the offline run answered differently.
#[derive(Clone, Debug)]
pub struct Difference {
    pub id: String,
    pub eval: Vec<Action>,
    pub drive: Vec<Action>,
    pub eval_success: bool,
    pub drive_success: bool,
}

/// `drive --compare`: the offline run of the same split and beam width (`eval`, or `eval
/// --paragraphs` with the splitter segmentation), and the episodes that differ.
pub struct Comparison {
    /// The offline run's summary line.
    pub offline: String,
    pub paragraphs: bool,
    pub compared: usize,
    pub differences: Vec<Difference>,
}

pub fn compare(opts: &DriveOptions, drive: &DriveReport) -> Result<Comparison> {
    let sail = Sail::load(&opts.sail)?;
    let (model, split, heldout, limit) = (opts.model.clone(), opts.split, opts.heldout.clone(), opts.limit);
    let (offline, differences) = if opts.paragraphs {
        let o = crate::paragraph::ParagraphOptions { model, split, beam: drive.beam, heldout, limit };
        let reports = crate::paragraph::eval_paragraphs(&sail, &o)?;
        let e = reports.iter().find(|x| x.segmentation == crate::paragraph::Segmentation::Split).context("eval --paragraphs gave no splitter report")?;
        let line = format!("eval --paragraphs (splitter) {} on {} {:?} ({} paragraphs, beam {}): success {:.2} %, position only {:.2} %", e.model, e.heldout, e.split, e.paragraphs_run, e.beam, e.success, e.position_success);
        (line, paragraph_differences(drive, e))
    } else {
        let o = crate::eval::EvalOptions { model, split, beam: drive.beam, heldout, limit, attention: false, progress: opts.progress, frames: None, perturb: None };
        let e = crate::eval::eval_model(&sail, &o)?;
        let line = format!("eval (offline beam) {} on {} {:?} ({} episodes, beam {}): success {:.2} %, position only {:.2} %", e.model, e.heldout, e.split, e.episodes_run, e.beam, e.success, e.position_success);
        (line, differences(drive, &e))
    };
    Ok(Comparison { offline, paragraphs: opts.paragraphs, compared: drive.episodes_run, differences })
}

impl std::fmt::Display for Comparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let flips = self.differences.iter().filter(|d| d.eval_success != d.drive_success).count();
        let (things, what) = if self.paragraphs { ("paragraphs", "action sequences or final poses") } else { ("episodes", "action sequences") };
        writeln!(f, "{}", self.offline)?;
        writeln!(f, "{} of {} {things} have different {what} ({flips} change success)", self.differences.len(), self.compared)?;
        let names = |v: &[Action]| v.iter().map(|a| a.name()).collect::<Vec<_>>().join(" ");
        let verdict = |ok: bool| if ok { "success" } else { "fail" };
        for d in self.differences.iter().take(20) {
            match self.paragraphs {
                true => writeln!(f, "  {}: eval [{}], drive [{}]", d.id, names(&d.eval), names(&d.drive))?,
                false => writeln!(f, "  {}: eval [{}] ({}), drive [{}] ({})", d.id, names(&d.eval), verdict(d.eval_success), names(&d.drive), verdict(d.drive_success))?,
            }
        }
        Ok(())
    }
}

/// Which episodes drive and the offline eval answer differently.
pub fn differences(drive: &DriveReport, eval: &crate::eval::EvalReport) -> Vec<Difference> {
    let mut out = Vec::new();
    for d in &drive.episodes {
        if let Some(e) = eval.episodes.iter().find(|e| e.id == d.id) {
            if e.actions != d.actions {
                out.push(Difference { id: d.id.clone(), eval: e.actions.clone(), drive: d.actions.clone(), eval_success: e.success, drive_success: d.success });
            }
        }
    }
    out
}

/// Which paragraphs drive and `eval --paragraphs` (the splitter segmentation) answer
/// differently. eval's actions are its sentences' actions one after the other, as the daemon
/// emits them.
pub fn paragraph_differences(drive: &DriveReport, eval: &crate::paragraph::ParagraphReport) -> Vec<Difference> {
    let mut out = Vec::new();
    for d in &drive.episodes {
        let (flat, ok) = match eval.paragraphs.iter().find(|e| e.id == d.id) {
            Some(e) if e.final_pose == d.final_pose && e.actions.iter().flatten().eq(d.actions.iter()) => continue,
            Some(e) => (e.actions.iter().flatten().copied().collect(), e.success),
            None => (Vec::new(), false),
        };
        out.push(Difference { id: d.id.clone(), eval: flat, drive: d.actions.clone(), eval_success: ok, drive_success: d.success });
    }
    out
}
