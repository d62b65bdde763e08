//! The step-wise navigator: `begin` runs the encoder once per instruction; each round runs
//! backbone (four frames per distinct pose) → head → decoder for the whole beam in one batch.
//! Every buffer is sized at construction from the manifest; the step loop allocates nothing.

use std::time::{Duration, Instant};

use anyhow::{ensure, Result};
use heapless::Vec as HVec;

use crate::beam::{Beam, Hyp, Scorer, World, MAX_BEAM};
use crate::model::{Kind, Model};
use crate::observe::{Observation, Observer};
use crate::pose::{Heading, Pose};
use crate::world::Action;

/// Where one round's time and allocations went (reset by `round`).
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStats {
    pub observe: Duration,
    /// Frames → normalised backbone input (and the comparison with the last run's views).
    pub preprocess: Duration,
    pub backbone: Duration,
    pub head: Duration,
    pub decoder: Duration,
    pub total: Duration,
    /// Backbone runs (distinct poses whose frames were seen this round).
    pub backbone_runs: u32,
    /// Frame sets whose four views were the last backbone run's (features reused, no run).
    pub backbone_reused: u32,
    /// Allocations (count, bytes) inside tract calls, when a counter is installed (`probe`).
    pub tract_allocs: (u64, u64),
    /// The batch-ladder rung (index into `Model::batches`) of the last decoder run.
    pub rung: usize,
    /// Tokens the last decoder run's plan was made for (its token rung, `Model::token_rung`).
    pub tokens: usize,
    /// The rung of the last round's head run; None when every pose's head output was cached.
    pub head_rung: Option<usize>,
    /// Rows (hypotheses, or distinct poses for the head) the head and the decoder ran on, summed
    /// over the rounds; a rung's padding rows not counted.
    pub head_rows: u32,
    pub decoder_rows: u32,
}

struct DecoderInputs {
    states: usize,
    mask: usize,
    v: Option<usize>,
    heading: Option<usize>,
    prev: usize,
    h: usize,
    c: usize,
    log_probs: usize,
    h_out: usize,
    c_out: usize,
    attention: usize,
}

/// Buffers of the recurrent state and the observations, by beam index.
struct Core {
    ix: DecoderInputs,
    hd: usize,
    t: usize,
    /// The instruction's token rung (`Model::token_rung`) and its decoders' token count.
    token_rung: usize,
    t_plan: usize,
    f4: usize,
    dv: usize,
    n_tokens: usize,
    h: Vec<f32>,
    c: Vec<f32>,
    next_h: Vec<f32>,
    next_c: Vec<f32>,
    attention: Vec<f32>,
    /// This round's distinct poses (`cache`), their features u and head outputs v by slot; which
    /// slots the head must run on (`fresh`); each unfinished row's slot.
    feats: Vec<f32>,
    v: Vec<f32>,
    cache: HVec<Pose, MAX_BEAM>,
    fresh: HVec<usize, MAX_BEAM>,
    slot_of_row: HVec<usize, MAX_BEAM>,
    rows: HVec<usize, MAX_BEAM>,
    /// Head outputs of the poses seen, kept across instructions.
    seen: HeadCache,
    /// The last frame set the backbone ran on and its features.
    last_views: LastViews,
    stats: StepStats,
}

/// The four views of the last backbone run and their features, to reuse when the next frame set
/// shows the same four images (a turn in place shows them in another order). The features of
/// identical bytes are the ones the backbone computed for them. Sized at construction; kept
/// across instructions.
struct LastViews {
    frames: Vec<u8>,
    features: Vec<f32>,
    valid: bool,
    /// Off: always run the backbone (for benchmarks of the plain path).
    enabled: bool,
}

impl LastViews {
    fn new(frame_bytes: usize, f4: usize) -> LastViews {
        LastViews { frames: vec![0; frame_bytes], features: vec![0.0; f4], valid: false, enabled: true }
    }

    /// When each of the four views of `frames` is byte for byte one of the last run's views (the
    /// same pose, or a turn in place), copies those views' features into `out` and says so.
    fn reuse(&self, frames: &[u8], out: &mut [f32]) -> bool {
        if !self.enabled || !self.valid || frames.len() != self.frames.len() || out.len() != self.features.len() {
            return false;
        }
        let (n, f) = (frames.len() / 4, out.len() / 4);
        let mut from = [0usize; 4];
        for (v, slot) in from.iter_mut().enumerate() {
            match (0..4).find(|&s| frames[v * n..(v + 1) * n] == self.frames[s * n..(s + 1) * n]) {
                Some(s) => *slot = s,
                None => return false,
            }
        }
        for (v, &s) in from.iter().enumerate() {
            out[v * f..(v + 1) * f].copy_from_slice(&self.features[s * f..(s + 1) * f]);
        }
        true
    }

    /// Remembers the frames and features of a backbone run.
    fn keep(&mut self, frames: &[u8], features: &[f32]) {
        if self.enabled {
            self.frames.copy_from_slice(frames);
            self.features.copy_from_slice(features);
            self.valid = true;
        }
    }
}

/// The head's output v for the last features u seen at each pose. A beam revisits the same imagined
/// poses round after round, and instruction after instruction on one map, and the atlas never
/// changes, so most rounds need no head run. v is a function of u alone, so an entry serves
/// whenever its u is bit for bit the one observed now, whatever instruction or map it came from (a
/// live frame set at a pose replaces the entry). The table lives as long as the navigator; when it
/// is half full it starts afresh (another map's poses, a camera that drifts).
struct HeadCache {
    poses: Vec<Option<Pose>>,
    u: Vec<f32>,
    v: Vec<f32>,
    len: usize,
    f4: usize,
    dv: usize,
}

impl HeadCache {
    /// Table slots (a power of two); at most half are filled, so probes stay short.
    const SLOTS: usize = 512;

    fn new(f4: usize, dv: usize) -> HeadCache {
        let n = if f4 == 0 { 0 } else { Self::SLOTS };
        HeadCache { poses: vec![None; n], u: vec![0.0; n * f4], v: vec![0.0; n * dv], len: 0, f4, dv }
    }

    fn clear(&mut self) {
        self.poses.fill(None);
        self.len = 0;
    }

    /// The slot holding `pose`, else the empty slot where it would go.
    fn slot(&self, pose: Pose) -> usize {
        let mask = Self::SLOTS - 1;
        let mut i = (pose.x as u32).wrapping_mul(0x9E37_79B1) ^ (pose.y as u32).wrapping_mul(0x85EB_CA77) ^ u32::from(pose.heading.degrees());
        loop {
            let k = i as usize & mask;
            match self.poses[k] {
                Some(p) if p != pose => i = i.wrapping_add(1),
                _ => return k,
            }
        }
    }

    fn get(&self, pose: Pose, u: &[f32]) -> Option<&[f32]> {
        if self.poses.is_empty() {
            return None;
        }
        let k = self.slot(pose);
        let same = self.poses[k].is_some() && self.u[k * self.f4..(k + 1) * self.f4].iter().zip(u).all(|(a, b)| a.to_bits() == b.to_bits());
        same.then(|| &self.v[k * self.dv..(k + 1) * self.dv])
    }

    fn put(&mut self, pose: Pose, u: &[f32], v: &[f32]) {
        let mut k = self.slot(pose);
        if self.poses[k].is_none() {
            if self.len >= Self::SLOTS / 2 {
                self.clear();
                k = self.slot(pose);
            }
            self.len += 1;
            self.poses[k] = Some(pose);
        }
        self.u[k * self.f4..(k + 1) * self.f4].copy_from_slice(u);
        self.v[k * self.dv..(k + 1) * self.dv].copy_from_slice(v);
    }
}

/// Times `f` into `slot` and counts the allocations it makes into `allocs`.
fn tract_call<T>(slot: &mut Duration, allocs: &mut (u64, u64), f: impl FnOnce() -> Result<T>) -> Result<T> {
    let (a0, b0) = crate::probe::allocs();
    let t0 = Instant::now();
    let r = f();
    *slot += t0.elapsed();
    let (a1, b1) = crate::probe::allocs();
    allocs.0 += a1 - a0;
    allocs.1 += b1 - b0;
    r
}

struct Scoring<'a> {
    model: &'a mut Model,
    core: &'a mut Core,
    observer: &'a mut dyn Observer,
}

impl Scorer for Scoring<'_> {
    fn score(&mut self, beam: &[Hyp], out: &mut [[f32; 4]]) -> Result<()> {
        let (model, core) = (&mut *self.model, &mut *self.core);
        let (hd, t, tp, tr, f4, dv) = (core.hd, core.t, core.t_plan, core.token_rung, core.f4, core.dv);
        core.rows.clear();
        for (i, h) in beam.iter().enumerate() {
            if !h.finished {
                let _ = core.rows.push(i);
            }
        }
        let n = core.rows.len();
        let rung = model.rung(n);
        core.stats.rung = rung;
        core.stats.tokens = tp;
        if model.kind() == Kind::Vg {
            // Each distinct pose of the round gets its features u (backbone or atlas), then its head
            // output v from the cache when the same u was seen at that pose before; the head
            // runs on the rest only, in one batch of the smallest rung that holds them.
            core.cache.clear();
            core.fresh.clear();
            core.slot_of_row.clear();
            for r in 0..n {
                let pose = beam[core.rows[r]].pose;
                let slot = match core.cache.iter().position(|p| *p == pose) {
                    Some(s) => s,
                    None => {
                        let s = core.cache.len();
                        let _ = core.cache.push(pose);
                        let dst = &mut core.feats[s * f4..(s + 1) * f4];
                        let t0 = Instant::now();
                        let obs = self.observer.observe(pose)?;
                        core.stats.observe += t0.elapsed();
                        match obs {
                            Observation::Frames(frames) => {
                                let t1 = Instant::now();
                                if core.last_views.reuse(frames, dst) {
                                    core.stats.preprocess += t1.elapsed();
                                    core.stats.backbone_reused += 1;
                                } else {
                                    let compare = t1.elapsed();
                                    let call = model.backbone_features(frames, dst)?;
                                    core.last_views.keep(frames, dst);
                                    let stats = &mut core.stats;
                                    stats.preprocess += compare + call.preprocess;
                                    stats.backbone += call.backbone;
                                    stats.tract_allocs.0 += call.tract_allocs.0;
                                    stats.tract_allocs.1 += call.tract_allocs.1;
                                    stats.backbone_runs += 1;
                                }
                            }
                            Observation::Features(x) => {
                                ensure!(x.len() == f4, "observation has {} features, the model needs {f4}", x.len());
                                dst.copy_from_slice(x);
                            }
                        }
                        match core.seen.get(pose, &core.feats[s * f4..(s + 1) * f4]) {
                            Some(v) => core.v[s * dv..(s + 1) * dv].copy_from_slice(v),
                            None => {
                                let _ = core.fresh.push(s);
                            }
                        }
                        s
                    }
                };
                let _ = core.slot_of_row.push(slot);
            }
            core.stats.head_rung = None;
            if !core.fresh.is_empty() {
                let hr = model.rung(core.fresh.len());
                core.stats.head_rung = Some(hr);
                core.stats.head_rows += core.fresh.len() as u32;
                let head = &mut model.heads[hr];
                let input = head.input_f32(0)?;
                for (k, &s) in core.fresh.iter().enumerate() {
                    input[k * f4..(k + 1) * f4].copy_from_slice(&core.feats[s * f4..(s + 1) * f4]);
                }
                let stats = &mut core.stats;
                tract_call(&mut stats.head, &mut stats.tract_allocs, || head.run())?;
                let out = head.output_f32(0)?;
                for (k, &s) in core.fresh.iter().enumerate() {
                    let v = &out[k * dv..(k + 1) * dv];
                    core.v[s * dv..(s + 1) * dv].copy_from_slice(v);
                    core.seen.put(core.cache[s], &core.feats[s * f4..(s + 1) * f4], v);
                }
            }
            let input = model.decoders[tr][rung].input_f32(core.ix.v.unwrap())?;
            for (r, &s) in core.slot_of_row.iter().enumerate() {
                input[r * dv..(r + 1) * dv].copy_from_slice(&core.v[s * dv..(s + 1) * dv]);
            }
        }
        let dec = &mut model.decoders[tr][rung];
        if let Some(ix) = core.ix.heading {
            let buf = dec.input_f32(ix)?;
            for (r, &i) in core.rows.iter().enumerate() {
                buf[r * 4..r * 4 + 4].fill(0.0);
                buf[r * 4 + beam[i].pose.heading.index()] = 1.0;
            }
        }
        let buf = dec.input_f32(core.ix.prev)?;
        for (r, &i) in core.rows.iter().enumerate() {
            buf[r * 4..r * 4 + 4].fill(0.0);
            if let Some(a) = beam[i].prev {
                buf[r * 4 + a.index()] = 1.0;
            }
        }
        for (ix, src) in [(core.ix.h, &core.h), (core.ix.c, &core.c)] {
            let buf = dec.input_f32(ix)?;
            for (r, &i) in core.rows.iter().enumerate() {
                buf[r * hd..(r + 1) * hd].copy_from_slice(&src[i * hd..(i + 1) * hd]);
            }
        }
        let stats = &mut core.stats;
        stats.decoder_rows += n as u32;
        tract_call(&mut stats.decoder, &mut stats.tract_allocs, || dec.run())?;
        let lp = dec.output_f32(core.ix.log_probs)?;
        let ho = dec.output_f32(core.ix.h_out)?;
        let co = dec.output_f32(core.ix.c_out)?;
        let at = dec.output_f32(core.ix.attention)?;
        for (r, &i) in core.rows.iter().enumerate() {
            out[i].copy_from_slice(&lp[r * 4..r * 4 + 4]);
            core.next_h[i * hd..(i + 1) * hd].copy_from_slice(&ho[r * hd..(r + 1) * hd]);
            core.next_c[i * hd..(i + 1) * hd].copy_from_slice(&co[r * hd..(r + 1) * hd]);
            // Past the plan's tokens the full-length plan's attention is exactly 0 (masked).
            let row = &mut core.attention[i * t..(i + 1) * t];
            row[..tp].copy_from_slice(&at[r * tp..(r + 1) * tp]);
            row[tp..].fill(0.0);
        }
        Ok(())
    }

    fn reorder(&mut self, parents: &[usize]) {
        let core = &mut *self.core;
        let hd = core.hd;
        for (j, &p) in parents.iter().enumerate() {
            core.h[j * hd..(j + 1) * hd].copy_from_slice(&core.next_h[p * hd..(p + 1) * hd]);
            core.c[j * hd..(j + 1) * hd].copy_from_slice(&core.next_c[p * hd..(p + 1) * hd]);
        }
    }
}

/// The answer of a decode.
#[derive(Clone, Debug)]
pub struct Decoded {
    pub actions: Vec<Action>,
    pub score: f64,
    pub final_pose: Pose,
    /// Whether the answer ends with STOP (else it was cut at max steps).
    pub finished: bool,
}

/// Per-step log-probabilities and attention along a given action sequence.
#[derive(Clone, Debug)]
pub struct Forced {
    pub log_probs: Vec<[f32; 4]>,
    /// One row of `n_tokens` weights per step.
    pub attention: Vec<Vec<f32>>,
}

pub struct Navigator {
    pub model: Model,
    pub beam: Beam,
    core: Core,
    live: Live,
}

/// The robot's own state between steps: where it is and the decoder state of the actions it
/// has taken. The beam plans from it; only the first planned action is committed.
struct Live {
    pose: Pose,
    prev: Option<Action>,
    h: Vec<f32>,
    c: Vec<f32>,
    next_h: Vec<f32>,
    next_c: Vec<f32>,
    steps: usize,
    stopped: bool,
}

impl Navigator {
    /// A navigator with a beam as wide as the model's plans (`Model::load(dir, width)`).
    pub fn new(model: Model) -> Result<Navigator> {
        let m = &model.manifest;
        let dec = &model.decoders[0][0];
        let vg = m.kind == Kind::Vg;
        let ix = DecoderInputs {
            states: dec.input_index("states")?,
            mask: dec.input_index("mask")?,
            v: if vg { Some(dec.input_index("v")?) } else { None },
            heading: if vg { Some(dec.input_index("heading")?) } else { None },
            prev: dec.input_index("prev_action")?,
            h: dec.input_index("h")?,
            c: dec.input_index("c")?,
            log_probs: dec.output_index("log_probs")?,
            h_out: dec.output_index("h_out")?,
            c_out: dec.output_index("c_out")?,
            attention: dec.output_index("attention")?,
        };
        let k = model.beam();
        let (hd, t) = (m.dims.decoder_hidden, m.max_tokens);
        let f4 = if vg { 4 * m.dims.feature } else { 0 };
        let core = Core {
            ix,
            hd,
            t,
            token_rung: 0,
            t_plan: t,
            f4,
            dv: m.dims.visual,
            n_tokens: 0,
            h: vec![0.0; k * hd],
            c: vec![0.0; k * hd],
            next_h: vec![0.0; k * hd],
            next_c: vec![0.0; k * hd],
            attention: vec![0.0; k * t],
            feats: vec![0.0; k * f4],
            v: vec![0.0; k * m.dims.visual],
            cache: HVec::new(),
            fresh: HVec::new(),
            slot_of_row: HVec::new(),
            rows: HVec::new(),
            seen: HeadCache::new(f4, m.dims.visual),
            last_views: LastViews::new(m.image.as_ref().map_or(0, |i| 4 * i.height * i.width * 3), f4),
            stats: StepStats::default(),
        };
        let beam = Beam::new(k, m.max_steps);
        let live = Live {
            pose: Pose::new(0, 0, Heading::North),
            prev: None,
            h: vec![0.0; hd],
            c: vec![0.0; hd],
            next_h: vec![0.0; hd],
            next_c: vec![0.0; hd],
            steps: 0,
            stopped: true,
        };
        Ok(Navigator { model, beam, core, live })
    }

    /// Tokenizes the instruction (refusing empty or oversized ones), runs the encoder once and
    /// starts the beam at `start`.
    pub fn begin(&mut self, text: &str, start: Pose) -> Result<()> {
        let n = self.model.vocab.encode_into(text, self.model.encoder.input_i64(0)?)?;
        let tr = self.model.token_rung(n);
        let tp = self.model.tokens_of(tr);
        let Model { encoder: enc, decoders, .. } = &mut self.model;
        enc.run()?;
        let (si, hi, ci) = (enc.output_index("states")?, enc.output_index("h0")?, enc.output_index("c0")?);
        let states = enc.output_f32(si)?;
        let per_token = states.len() / self.core.t;
        for dec in &mut decoders[tr] {
            dec.input_f32(self.core.ix.states)?.copy_from_slice(&states[..tp * per_token]);
            let mask = dec.input_f32(self.core.ix.mask)?;
            mask.fill(0.0);
            mask[..n].fill(1.0);
            // once per instruction, so that the step loop's decoder calls allocate alike
            dec.prepare()?;
        }
        self.core.token_rung = tr;
        self.core.t_plan = tp;
        let hd = self.core.hd;
        self.core.h[..hd].copy_from_slice(enc.output_f32(hi)?);
        self.core.c[..hd].copy_from_slice(enc.output_f32(ci)?);
        self.core.n_tokens = n;
        self.beam.max_steps = self.model.manifest.max_steps;
        self.beam.reset(start);
        self.live.pose = start;
        self.live.prev = None;
        self.live.h.copy_from_slice(&self.core.h[..hd]);
        self.live.c.copy_from_slice(&self.core.c[..hd]);
        self.live.steps = 0;
        self.live.stopped = false;
        Ok(())
    }

    /// One step on the robot (after `begin`): plans from the robot's current state and commits
    /// the first action only. With width 1 that is greedy decoding (one round); wider, the
    /// receding-horizon beam: the observer serves the live frames at the robot's pose and
    /// imagined ones (an atlas) elsewhere. After STOP or max steps, `stopped()` is true.
    pub fn step(&mut self, world: World, observer: &mut dyn Observer) -> Result<Action> {
        ensure!(!self.live.stopped, "no instruction is running (call begin first)");
        let hd = self.core.hd;
        let max = self.model.manifest.max_steps;
        self.beam.max_steps = max - self.live.steps;
        self.beam.reset_to(self.live.pose, self.live.prev);
        self.core.h[..hd].copy_from_slice(&self.live.h);
        self.core.c[..hd].copy_from_slice(&self.live.c);
        let t0 = Instant::now();
        self.core.stats = StepStats::default();
        let mut done = {
            let mut scoring = Scoring { model: &mut self.model, core: &mut self.core, observer };
            self.beam.round(&mut scoring, world)?
        };
        // The decoder state after the robot's current pose, whatever action follows.
        self.live.next_h.copy_from_slice(&self.core.next_h[..hd]);
        self.live.next_c.copy_from_slice(&self.core.next_c[..hd]);
        while self.beam.width > 1 && !done {
            let mut scoring = Scoring { model: &mut self.model, core: &mut self.core, observer };
            done = self.beam.round(&mut scoring, world)?;
        }
        self.core.stats.total = t0.elapsed();
        let action = self.beam.answer().actions[0];
        std::mem::swap(&mut self.live.h, &mut self.live.next_h);
        std::mem::swap(&mut self.live.c, &mut self.live.next_c);
        self.live.prev = Some(action);
        self.live.pose = world.step(self.live.pose, action);
        self.live.steps += 1;
        // Like the offline beam, the sequence is cut after max steps.
        self.live.stopped = action == Action::Stop || self.live.steps >= max;
        Ok(action)
    }

    /// Whether a frame set whose four views are each one of the last backbone run's reuses that
    /// run's features instead of running the backbone (on by default).
    pub fn set_view_reuse(&mut self, on: bool) {
        self.core.last_views.enabled = on;
        self.core.last_views.valid = false;
    }

    /// The robot's pose as the navigator tracks it (after `begin` and each `step`).
    pub fn pose(&self) -> Pose {
        self.live.pose
    }

    /// Whether the running instruction has finished (or none was begun).
    pub fn stopped(&self) -> bool {
        self.live.stopped
    }

    /// One beam round: every unfinished hypothesis observes its own pose. Returns whether the
    /// search is over. With width 1 the last action of `beam.hyps()[0]` is the greedy step.
    pub fn round(&mut self, world: World, observer: &mut dyn Observer) -> Result<bool> {
        self.core.stats = StepStats::default();
        let t0 = Instant::now();
        let mut scoring = Scoring { model: &mut self.model, core: &mut self.core, observer };
        let done = self.beam.round(&mut scoring, world)?;
        self.core.stats.total = t0.elapsed();
        Ok(done)
    }

    pub fn stats(&self) -> StepStats {
        self.core.stats
    }

    /// The paper's decoding: the full beam from `start`, each hypothesis observing its own pose.
    pub fn decode(&mut self, text: &str, start: Pose, world: World, observer: &mut dyn Observer) -> Result<Decoded> {
        self.begin(text, start)?;
        while !self.round(world, observer)? {}
        let best = self.beam.answer();
        Ok(Decoded { actions: best.actions.to_vec(), score: best.score as f64, final_pose: best.pose, finished: best.finished })
    }

    /// Runs the decoder along `actions` (teacher forcing) with a single hypothesis and returns
    /// the unmasked log-probabilities and the attention of every step.
    pub fn force(&mut self, text: &str, start: Pose, actions: &[Action], world: World, observer: &mut dyn Observer) -> Result<Forced> {
        self.begin(text, start)?;
        let mut hyp = [Hyp { pose: start, prev: None, score: 0.0, actions: Default::default(), finished: false }];
        let mut lp = [[0.0f32; 4]];
        let mut out = Forced { log_probs: Vec::new(), attention: Vec::new() };
        for &a in actions {
            let mut scoring = Scoring { model: &mut self.model, core: &mut self.core, observer };
            scoring.score(&hyp, &mut lp)?;
            scoring.reorder(&[0]);
            out.log_probs.push(lp[0]);
            out.attention.push(self.core.attention[..self.core.n_tokens].to_vec());
            if a != Action::Stop {
                ensure!(a != Action::Move || world.can_move(hyp[0].pose), "forced MOVE from {} has no edge ahead", hyp[0].pose);
                hyp[0].pose = world.step(hyp[0].pose, a);
            }
            hyp[0].prev = Some(a);
        }
        Ok(out)
    }
}
