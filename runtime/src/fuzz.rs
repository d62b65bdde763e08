//! `runtime fuzz`: seeded mutation fuzzing of what the runtime reads from outside (issue 10 item 8): the map
//! XML and instruction JSON loaders, the model manifest, the daemon's frame gate and its START request check.
//! Each case is a valid input (the SAIL files, a shipped model's manifest, a run of frame sets, requests)
//! mutated one to eight times (bit flips, syntax bytes, deleted, repeated and inserted runs, truncation,
//! splices of another valid input). A case passes when the code returns, accepting or refusing; it fails when
//! it panics, or when the gate or the request check accept what their contract refuses. Deterministic per
//! seed; no dependency beyond std.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::daemon::read_start;
use crate::gate::{Accepted, FrameGate, Window};
use crate::ipc::{FrameHeader, InstructionRequest, Op, LAYOUT_VERSION, MAX_TEXT};
use crate::model::Manifest;
use crate::pose::Heading;
use crate::rng::Rng;
use crate::sail::{self, Map};
use crate::tokenizer::Vocab;

pub const TARGETS: [&str; 5] = ["map-xml", "instructions-json", "manifest", "frame-gate", "instruction-request"];

#[derive(Debug, serde::Serialize)]
pub struct TargetReport {
    pub target: &'static str,
    pub cases: u64,
    /// Cases the code accepted, and refused with an error.
    pub accepted: u64,
    pub refused: u64,
    /// Cases that panicked or broke the target's contract; the first one's message and input length.
    pub failures: u64,
    pub first_failure: Option<String>,
    pub seconds: f64,
}

#[derive(Debug, serde::Serialize)]
pub struct FuzzReport {
    pub seed: u64,
    pub targets: Vec<TargetReport>,
}

impl FuzzReport {
    pub fn failures(&self) -> u64 {
        self.targets.iter().map(|t| t.failures).sum()
    }
}

impl std::fmt::Display for FuzzReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "fuzz, seed {}: mutated valid inputs; a failure is a panic or a contract broken", self.seed)?;
        writeln!(f, "{:<20} {:>9} {:>9} {:>9} {:>9} {:>10}", "target", "cases", "accepted", "refused", "failures", "cases/s")?;
        for t in &self.targets {
            writeln!(f, "{:<20} {:>9} {:>9} {:>9} {:>9} {:>10.0}", t.target, t.cases, t.accepted, t.refused, t.failures, t.cases as f64 / t.seconds.max(1e-9))?;
            if let Some(m) = &t.first_failure {
                writeln!(f, "  first failure: {m}")?;
            }
        }
        Ok(())
    }
}

/// `rng.below` for lengths and indices.
fn pick(rng: &mut Rng, n: usize) -> usize {
    rng.below(n as u64) as usize
}

/// Bytes that matter to the parsers' syntax and to the binary layouts' fields.
const INTERESTING: &[u8] = b"<>\"'{}[],:/=.-+09 \n\t\\&;eE\x00\x7f\xff\x80";

fn mutate(rng: &mut Rng, corpus: &[Vec<u8>], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&corpus[pick(rng, corpus.len())]);
    let cap = 2 * out.len() + 1024;
    for _ in 0..1 + pick(rng, 8) {
        let len = out.len();
        let at = pick(rng, len + 1);
        match pick(rng, 7) {
            0 if len > 0 => out[at.min(len - 1)] ^= 1 << pick(rng, 8),
            1 if len > 0 => out[at.min(len - 1)] = INTERESTING[pick(rng, INTERESTING.len())],
            2 => {
                let n = (1 + pick(rng, 16)).min(len - at);
                out.drain(at..at + n);
            }
            3 => {
                let n = (1 + pick(rng, 64)).min(len - at);
                let run = out[at..at + n].to_vec();
                out.splice(at..at, run);
            }
            4 => {
                let run: Vec<u8> = (0..1 + pick(rng, 8)).map(|_| rng.next() as u8).collect();
                out.splice(at..at, run);
            }
            5 => out.truncate(at),
            _ => {
                let other = &corpus[pick(rng, corpus.len())];
                let from = pick(rng, other.len() + 1);
                out.truncate(at);
                out.extend_from_slice(&other[from..]);
            }
        }
        out.truncate(cap);
    }
}

/// What a case did: accepted, refused, or broke the contract (the message says how).
enum Verdict {
    Accepted,
    Refused,
    Broken(String),
}

type Check = Box<dyn FnMut(&[u8]) -> Verdict>;

fn verdict<T, E>(r: Result<T, E>) -> Verdict {
    if r.is_ok() { Verdict::Accepted } else { Verdict::Refused }
}

/// One target's valid inputs and the check each case runs.
fn target(name: &str, sail_dir: &Path, model: &Path) -> Result<(Vec<Vec<u8>>, Check)> {
    Ok(match name {
        "map-xml" => {
            let corpus = sail::MAP_NAMES.iter().map(|m| std::fs::read(sail::map_path(sail_dir, m))).collect::<Result<Vec<_>, _>>()
                .with_context(|| format!("cannot read the SAIL maps under {}", sail_dir.display()))?;
            (corpus, Box::new(|b: &[u8]| verdict(sail::parse_map(Path::new("fuzz.xml"), "grid", &String::from_utf8_lossy(b)))))
        }
        "instructions-json" => {
            // Three instructions of each file, not the whole file: a case is then a few tens of µs.
            let mut corpus = Vec::new();
            for m in sail::MAP_NAMES {
                for kind in ["SingleSentence", "Paragraph"] {
                    let p = sail::instructions_path(sail_dir, kind, m);
                    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
                    let mut v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{} is not JSON", p.display()))?;
                    if let Some(list) = v.pointer_mut("/examples/example").and_then(|x| x.as_array_mut()) {
                        list.truncate(3);
                    }
                    corpus.push(serde_json::to_vec_pretty(&v)?);
                }
            }
            (corpus, Box::new(|b: &[u8]| verdict(sail::parse_instructions(Path::new("fuzz.json"), "grid", &String::from_utf8_lossy(b)))))
        }
        "manifest" => {
            let p = model.join("manifest.json");
            let corpus = vec![std::fs::read(&p).with_context(|| format!("cannot read {}", p.display()))?];
            (corpus, Box::new(|b: &[u8]| verdict(Manifest::parse(Path::new("fuzz/manifest.json"), &String::from_utf8_lossy(b)))))
        }
        "frame-gate" => (vec![frame_run()], Box::new(check_frames)),
        "instruction-request" => {
            let vocab = Vocab::load(&model.join("vocab.json"))?;
            let map = sail::load_map(sail_dir, "jelly")?;
            let corpus = ["turn left and go forward to the sofa.", "go to the end of the hall. turn right! stop at the chair?", "face the octagon carpet"]
                .iter()
                .map(|t| request_bytes(Op::Start as u32, t.as_bytes(), Some((map.nodes[0].x, map.nodes[0].y, 90))))
                .collect();
            let mut scratch = vec![0i64; 64];
            (corpus, Box::new(move |b: &[u8]| check_request(b, &map, &vocab, &mut scratch)))
        }
        other => bail!("unknown fuzz target {other:?}: use one of {}", TARGETS.join(", ")),
    })
}

// ---------------------------------------------------------------- the frame gate

const FRAME: usize = 37; // sequence u64, timestamp offset i64, layout u32, heading u32, width u32, height u32, len u32, origin u8
const W: u32 = 64;

/// Four good frame sets, 1 ms apart, of one camera.
fn frame_run() -> Vec<u8> {
    let mut out = Vec::new();
    for i in 0..4u64 {
        out.extend_from_slice(&(i + 1).to_le_bytes());
        out.extend_from_slice(&((i as i64) * 1_000_000).to_le_bytes());
        for v in [LAYOUT_VERSION, 0, W, W, 4 * W * W * 3] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(1);
    }
    out
}

/// The frame sets of a case through one gate, an instruction running from the first: the gate must never
/// accept a frame set of another layout, size or payload length, nor one captured before the window.
fn check_frames(b: &[u8]) -> Verdict {
    let mut gate: FrameGate<u8> = FrameGate::new(W, W, Duration::from_millis(200));
    let (base, mut gaps, mut any) = (10_000_000_000u64, 0u64, false);
    let window = Window { not_before_ns: base, steps: 0, heading: Heading::North };
    for f in b.chunks_exact(FRAME) {
        let u64_at = |i: usize| u64::from_le_bytes(f[i..i + 8].try_into().unwrap());
        let u32_at = |i: usize| u32::from_le_bytes(f[i..i + 4].try_into().unwrap());
        let h = FrameHeader {
            sequence: u64_at(0),
            timestamp_ns: base.wrapping_add(u64_at(8)),
            layout_version: u32_at(16),
            heading: u32_at(20),
            width: u32_at(24),
            height: u32_at(28),
        };
        let len = u32_at(32) as usize;
        let now = base + 50_000_000;
        match gate.check(&h, f[36], len, now, Some(window), &mut gaps) {
            Ok(Accepted::Valid { .. }) | Ok(Accepted::Idle) => {
                if h.layout_version != LAYOUT_VERSION || (h.width, h.height) != (W, W) || len != gate.frame_bytes() {
                    return Verdict::Broken(format!("accepted a frame set of layout {} size {}x{} payload {len}", h.layout_version, h.width, h.height));
                }
                if h.timestamp_ns < window.not_before_ns {
                    return Verdict::Broken(format!("accepted a frame set captured {} ns before the window", window.not_before_ns - h.timestamp_ns));
                }
                any = true;
            }
            Err(_) => {}
        }
    }
    if any { Verdict::Accepted } else { Verdict::Refused }
}

// ---------------------------------------------------------------- START requests

const REQUEST: usize = 24 + MAX_TEXT; // op, text_len, has_start, x, y, heading: u32 / i32; then the text field

fn request_bytes(op: u32, text: &[u8], start: Option<(i32, i32, u32)>) -> Vec<u8> {
    let (has, x, y, h) = start.map_or((0, 0, 0, 0), |(x, y, h)| (1u32, x, y, h));
    let mut out = Vec::with_capacity(REQUEST);
    for v in [op, text.len() as u32, has] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&x.to_le_bytes());
    out.extend_from_slice(&y.to_le_bytes());
    out.extend_from_slice(&h.to_le_bytes());
    out.extend_from_slice(text);
    out
}

/// A request's bytes as the daemon would find them in shared memory (short cases are zero-padded), checked
/// with and without a known map: an accepted START has the text it says, at least one sentence, and, with the
/// map, a start on one of its nodes.
fn check_request(b: &[u8], map: &Map, vocab: &Vocab, scratch: &mut [i64]) -> Verdict {
    let mut raw = [0u8; REQUEST];
    let n = b.len().min(REQUEST);
    raw[..n].copy_from_slice(&b[..n]);
    let u32_at = |i: usize| u32::from_le_bytes(raw[i..i + 4].try_into().unwrap());
    let mut r = InstructionRequest { op: u32_at(0), text_len: u32_at(4), has_start: u32_at(8), start_x: u32_at(12) as i32, start_y: u32_at(16) as i32, start_heading: u32_at(20), ..Default::default() };
    r.text.copy_from_slice(&raw[24..]);
    let mut accepted = false;
    for known in [Some(map), None] {
        if let Ok((text, start, sentences)) = read_start(&r, known, vocab, scratch) {
            if text.len() != r.text_len as usize || sentences == 0 {
                return Verdict::Broken(format!("accepted text of {} bytes (text_len {}) with {sentences} sentences", text.len(), r.text_len));
            }
            if known.is_some() && map.node_at(start.x, start.y).is_none() {
                return Verdict::Broken(format!("accepted a start ({}, {}) off map {}", start.x, start.y, map.name));
            }
            accepted = true;
        }
    }
    if accepted { Verdict::Accepted } else { Verdict::Refused }
}

// ---------------------------------------------------------------- the run

/// `rep.cases` mutated cases of `corpus` through `check`, counted into `rep`; `last_panic` is where the panic
/// hook leaves a panic's message.
fn run_cases(corpus: &[Vec<u8>], check: &mut dyn FnMut(&[u8]) -> Verdict, mut rng: Rng, last_panic: &Mutex<Option<String>>, rep: &mut TargetReport) {
    let mut case = Vec::new();
    for _ in 0..rep.cases {
        mutate(&mut rng, corpus, &mut case);
        let broken = match catch_unwind(AssertUnwindSafe(|| check(&case))) {
            Ok(Verdict::Accepted) => {
                rep.accepted += 1;
                None
            }
            Ok(Verdict::Refused) => {
                rep.refused += 1;
                None
            }
            Ok(Verdict::Broken(m)) => Some(m),
            Err(_) => Some(format!("panic: {}", last_panic.lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default())),
        };
        if let Some(m) = broken {
            rep.failures += 1;
            rep.first_failure.get_or_insert_with(|| format!("{m} (a case of {} bytes)", case.len()));
        }
    }
}

/// Runs `cases` cases of each of `targets` (every target when empty) from `seed`, the SAIL files under
/// `sail_dir` and the model in `model` (its manifest and vocabulary) as the valid inputs. `progress` gets
/// each target's report as it ends.
pub fn fuzz(targets: &[String], cases: u64, seed: u64, sail_dir: &Path, model: &Path, progress: &mut dyn FnMut(&TargetReport)) -> Result<FuzzReport> {
    let names: Vec<String> = if targets.is_empty() { TARGETS.iter().map(|s| s.to_string()).collect() } else { targets.to_vec() };
    // A panic is a counted result here, not an error to print: the hook keeps the first message per target.
    let last_panic: Arc<Mutex<Option<String>>> = Arc::default();
    let seen = last_panic.clone();
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        *seen.lock().unwrap_or_else(|e| e.into_inner()) = Some(info.to_string());
    }));
    let mut run = || -> Result<Vec<TargetReport>> {
        let mut reports = Vec::new();
        for (k, name) in names.iter().enumerate() {
            let (corpus, mut check) = target(name, sail_dir, model)?;
            let t0 = Instant::now();
            let rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(k as u64 + 1) | 1);
            let mut rep = TargetReport { target: TARGETS.iter().find(|t| *t == name).copied().unwrap_or("?"), cases, accepted: 0, refused: 0, failures: 0, first_failure: None, seconds: 0.0 };
            run_cases(&corpus, &mut check, rng, &last_panic, &mut rep);
            rep.seconds = t0.elapsed().as_secs_f64();
            progress(&rep);
            reports.push(rep);
        }
        Ok(reports)
    };
    let reports = run();
    std::panic::set_hook(previous);
    Ok(FuzzReport { seed, targets: reports? })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutation_is_deterministic_per_seed_and_changes_the_input() {
        let corpus = vec![b"<map name=\"Grid\"><nodes></nodes></map>".to_vec()];
        let cases = |seed| {
            let mut rng = Rng(seed);
            let mut out = Vec::new();
            (0..50).map(|_| { mutate(&mut rng, &corpus, &mut out); out.clone() }).collect::<Vec<_>>()
        };
        assert_eq!(cases(7), cases(7));
        assert_ne!(cases(7), cases(8));
        assert!(cases(7).iter().filter(|c| **c != corpus[0]).count() >= 45);
    }

    #[test]
    fn a_panicking_or_contract_breaking_case_is_counted_with_its_message() {
        let corpus = vec![vec![b'a'; 32]];
        let panic = Mutex::new(Some("boom at byte 0".to_string())); // as the hook would leave it
        let mut rep = TargetReport { target: "t", cases: 400, accepted: 0, refused: 0, failures: 0, first_failure: None, seconds: 0.0 };
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let mut check = |b: &[u8]| -> Verdict {
            match b.first() {
                Some(&0) => panic!("zero"),
                Some(&b'a') => Verdict::Accepted,
                None => Verdict::Broken("empty".into()),
                _ => Verdict::Refused,
            }
        };
        run_cases(&corpus, &mut check, Rng(3), &panic, &mut rep);
        std::panic::set_hook(prev);
        assert_eq!(rep.accepted + rep.refused + rep.failures, 400);
        assert!(rep.accepted > 0 && rep.refused > 0 && rep.failures > 0, "{rep:?}");
        assert!(rep.first_failure.as_deref().is_some_and(|m| m.starts_with("panic: boom") || m.starts_with("empty")), "{rep:?}");
    }

    #[test]
    fn the_valid_inputs_are_accepted_before_they_are_mutated() {
        let run = frame_run();
        assert!(matches!(check_frames(&run), Verdict::Accepted));
        assert!(matches!(check_frames(&run[..FRAME - 1]), Verdict::Refused));
    }
}
