//! The daemon's frame gate: whether a received frame set is answered, ignored (no instruction
//! runs) or refused, and why. Pure: no processes, no IPC, no logging; the daemon's loop logs,
//! counts and sends what it decides (`daemon::serve`).
//!
//! The checks, in order (the first that fails names the refusal): the sequence number is
//! received (every number counts as received, whatever the verdict: only numbers that never came
//! are gaps), layout version, sequence number (repeated or old), size, heading; then, only while
//! an instruction runs, the capture time: not from the future beyond `FUTURE_TOLERANCE_NS`, not
//! older than the maximum age, not before the acceptance or the last action.

use std::time::Duration;

use crate::ipc::{FrameHeader, Msg, Refusal, FUTURE_TOLERANCE_NS, HEADING_UNKNOWN, LAYOUT_VERSION};
use crate::msg;
use crate::pose::Heading;

/// The camera stream the daemon follows: the publisher, the highest sequence number received
/// from it, and which of the 64 numbers below that one were skipped and have not arrived since.
struct Stream<O> {
    origin: Option<O>,
    last_sequence: Option<u64>,
    /// Bit i: number `last_sequence - 1 - i` was skipped (counted in `sequence_gaps`).
    missing: u64,
}

impl<O> Default for Stream<O> {
    fn default() -> Self {
        Stream { origin: None, last_sequence: None, missing: 0 }
    }
}

/// A frame set's number against its stream (every number is received, whatever the verdict on
/// its frame set).
#[derive(Debug, PartialEq, Eq)]
enum Seq {
    /// Above the last one; `skipped` numbers between them never came (new gaps).
    New { skipped: u64 },
    /// The last one again.
    Repeated { last: u64 },
    /// Below the last one; `filled` when it was counted as a gap (it is no longer one).
    Late { last: u64, filled: bool },
}

impl<O> Stream<O> {
    fn receive(&mut self, n: u64) -> Seq {
        let Some(last) = self.last_sequence else {
            self.last_sequence = Some(n);
            self.missing = 0;
            return Seq::New { skipped: 0 };
        };
        if n > last {
            let shift = n - last;
            let skipped = shift - 1;
            let new_gaps = if skipped >= 64 { u64::MAX } else { (1u64 << skipped) - 1 };
            let kept = if shift >= 64 { 0 } else { self.missing << shift };
            self.missing = kept | new_gaps;
            self.last_sequence = Some(n);
            Seq::New { skipped }
        } else if n == last {
            Seq::Repeated { last }
        } else {
            let i = last - 1 - n;
            let filled = i < 64 && self.missing & (1u64 << i) != 0;
            if filled {
                self.missing &= !(1u64 << i);
            }
            Seq::Late { last, filled }
        }
    }
}

/// What the gate needs of the running instruction.
#[derive(Clone, Copy, Debug)]
pub struct Window {
    /// Frame sets captured before this (acceptance, then each action's publish time) are stale.
    pub not_before_ns: u64,
    /// Actions so far (0: `not_before_ns` is the acceptance).
    pub steps: u32,
    /// The navigator's heading, which a frame set's known heading should match.
    pub heading: Heading,
}

/// A frame set that passed the gate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Accepted {
    /// Well-formed, but no instruction runs: counted as idle, not answered.
    Idle,
    /// To be answered with exactly one action; `heading_mismatch` when its known heading differs
    /// from the navigator's (acted on anyway).
    Valid { heading_mismatch: bool },
}

/// A frame set the gate refused: the `FRAME_REJECTED` code and the human-readable reason.
pub struct Refused {
    pub why: Refusal,
    pub message: Msg,
}

impl std::fmt::Debug for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}: {}", self.why, self.message.as_str())
    }
}

/// The frame gate of one daemon: the frame size its model reads, the maximum age, and the camera
/// stream it follows. `O` names a camera (an iceoryx2 publisher id in the daemon): a frame set of
/// another camera than the last one's starts a new stream (its first number may be any).
pub struct FrameGate<O = iceoryx2::identifiers::UniquePublisherId> {
    width: u32,
    height: u32,
    max_age: Duration,
    stream: Stream<O>,
}

impl<O: PartialEq + Copy> FrameGate<O> {
    pub fn new(width: u32, height: u32, max_age: Duration) -> Self {
        FrameGate { width, height, max_age, stream: Stream::default() }
    }

    /// Bytes of a frame set: 4 views of width × height × 3.
    pub fn frame_bytes(&self) -> usize {
        4 * self.width as usize * self.height as usize * 3
    }

    /// Forgets the camera stream (the next frame set starts a new one, whoever sends it).
    pub fn reset(&mut self) {
        self.stream = Stream::default();
    }

    /// The verdict on a frame set with header `h` and `len` payload bytes from camera `origin`,
    /// taken at `now_ns` (CLOCK_MONOTONIC), while `running` (None: no instruction runs).
    /// `sequence_gaps` is kept up to date whatever the verdict (it goes down when a skipped
    /// number arrives late).
    pub fn check(&mut self, h: &FrameHeader, origin: O, len: usize, now_ns: u64, running: Option<Window>, sequence_gaps: &mut u64) -> Result<Accepted, Refused> {
        let refuse = |why, message| Err(Refused { why, message });
        if self.stream.origin != Some(origin) {
            self.stream = Stream { origin: Some(origin), ..Stream::default() };
        }
        // The number is received whatever becomes of the frame set: only numbers that never
        // came are gaps.
        let seq = self.stream.receive(h.sequence);
        match seq {
            // Saturating: a camera whose numbers jump towards u64::MAX must not wrap the count.
            Seq::New { skipped } => *sequence_gaps = sequence_gaps.saturating_add(skipped),
            Seq::Late { filled: true, .. } => *sequence_gaps -= 1,
            _ => {}
        }
        if h.layout_version != LAYOUT_VERSION {
            return refuse(Refusal::Layout, msg!("layout version {}, this daemon reads {LAYOUT_VERSION}", h.layout_version));
        }
        match seq {
            Seq::New { .. } => {}
            Seq::Repeated { last } => return refuse(Refusal::Sequence, msg!("repeated sequence number {} (last was {last})", h.sequence)),
            Seq::Late { last, filled } => {
                let gap = if filled { "; it had been counted as a gap and no longer is" } else { "" };
                return refuse(Refusal::Sequence, msg!("old sequence number {} (last was {last}){gap}", h.sequence));
            }
        }
        let (fw, fh, frame_bytes) = (self.width, self.height, self.frame_bytes());
        if h.width != fw || h.height != fh || len != frame_bytes {
            return refuse(Refusal::Size, msg!("{}x{} with {len} bytes, the model needs 4 views of {fw}x{fh}x3 = {frame_bytes} bytes", h.width, h.height));
        }
        // Compared as u32: a cast to u16 first would pass 65 626 as 90.
        if h.heading != HEADING_UNKNOWN && !Heading::ALL.iter().any(|d| d.degrees() as u32 == h.heading) {
            return refuse(Refusal::Heading, msg!("heading {} is not 0, 90, 180, 270 or unknown", h.heading));
        }
        let Some(run) = running else {
            return Ok(Accepted::Idle);
        };
        if h.timestamp_ns > now_ns + FUTURE_TOLERANCE_NS {
            let ahead = (h.timestamp_ns - now_ns) as f64 / 1e6;
            return refuse(Refusal::Stale, msg!("timestamp {} ns is {ahead:.3} ms in the future (now {now_ns}; CLOCK_MONOTONIC, tolerance {} ms)", h.timestamp_ns, FUTURE_TOLERANCE_NS / 1_000_000));
        }
        let age = now_ns.saturating_sub(h.timestamp_ns);
        if age > self.max_age.as_nanos() as u64 {
            return refuse(Refusal::Stale, msg!("captured {:.1} ms ago (max {} ms)", age as f64 / 1e6, self.max_age.as_millis()));
        }
        if h.timestamp_ns < run.not_before_ns {
            let what = if run.steps == 0 { "the instruction was accepted" } else { "the last action was published" };
            return refuse(Refusal::Stale, msg!("captured {:.3} ms before {what}", (run.not_before_ns - h.timestamp_ns) as f64 / 1e6));
        }
        Ok(Accepted::Valid { heading_mismatch: h.heading != HEADING_UNKNOWN && h.heading != run.heading.degrees() as u32 })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: u64 = 1_000_000_000_000;
    const W: u32 = 16;
    const BYTES: usize = 4 * 16 * 16 * 3;

    fn gate() -> FrameGate<u32> {
        FrameGate::new(W, W, Duration::from_millis(2000))
    }

    /// A well-formed header: sequence `seq`, captured `ago_ns` before `NOW`.
    fn header(seq: u64, ago_ns: u64) -> FrameHeader {
        FrameHeader { sequence: seq, timestamp_ns: NOW - ago_ns, layout_version: LAYOUT_VERSION, heading: HEADING_UNKNOWN, width: W, height: W }
    }

    /// An instruction accepted 1 s before `NOW`, no action yet, the robot facing 90.
    fn running() -> Option<Window> {
        Some(Window { not_before_ns: NOW - 1_000_000_000, steps: 0, heading: Heading::East })
    }

    /// The verdict, with the refusal as (code, message) for exact comparison.
    fn verdict(r: Result<Accepted, Refused>) -> Result<Accepted, (Refusal, String)> {
        r.map_err(|e| (e.why, e.message.as_str().to_string()))
    }

    /// Camera 1's frame set `h` of `BYTES` bytes at `NOW`.
    fn check(g: &mut FrameGate<u32>, h: FrameHeader, run: Option<Window>, gaps: &mut u64) -> Result<Accepted, (Refusal, String)> {
        verdict(g.check(&h, 1, BYTES, NOW, run, gaps))
    }

    const VALID: Result<Accepted, (Refusal, String)> = Ok(Accepted::Valid { heading_mismatch: false });

    fn refused(why: Refusal, m: &str) -> Result<Accepted, (Refusal, String)> {
        Err((why, m.to_string()))
    }

    use crate::rng::Rng;

    #[test]
    fn random_headers_get_the_verdict_a_reference_gives() {
        // 200 000 frame sets from two cameras, with random (mostly well-formed) fields, against a
        // reference written from the README's rules: the first failing check names the refusal,
        // a frame set is answered only while an instruction runs, and the gap count is the
        // numbers of the current camera's stream never received (numbers stay within 64 of the
        // last one here, the window the gate remembers).
        let mut rng = Rng(0x5eed_1234_abcd_0001);
        let mut g = gate();
        let mut gaps = 0u64;
        let (mut origin, mut seen, mut first, mut last) = (None::<u32>, std::collections::BTreeSet::new(), 0u64, 0u64);
        for _ in 0..200_000 {
            let camera = if rng.below(50) == 0 { 2 } else { 1 };
            let sequence = if seen.is_empty() || origin != Some(camera) { 1 + rng.below(1000) } else { (last + 8).saturating_sub(rng.below(16)) };
            let ago = [0, 1_000_000, 2_500_000_000][rng.below(3) as usize] + rng.below(1000);
            let mut h = FrameHeader { sequence, ..header(sequence, 0) };
            h.timestamp_ns = if rng.below(20) == 0 { NOW + 1_000_000 + rng.below(2) } else { NOW - ago.min(NOW) };
            h.layout_version = if rng.below(30) == 0 { LAYOUT_VERSION + 1 } else { LAYOUT_VERSION };
            h.width = if rng.below(30) == 0 { W * 2 } else { W };
            h.heading = [HEADING_UNKNOWN, 0, 90, 180, 270, 45, 360, 65_536 + 90][rng.below(8) as usize];
            let len = if rng.below(30) == 0 { BYTES - 1 } else { BYTES };
            let run = match rng.below(3) {
                0 => None,
                _ => Some(Window { not_before_ns: NOW - 1_500_000_000, steps: rng.below(3) as u32, heading: Heading::ALL[rng.below(4) as usize] }),
            };
            // The reference.
            if origin != Some(camera) {
                (origin, seen, first, last) = (Some(camera), Default::default(), sequence, sequence);
            }
            let fresh = seen.is_empty() || sequence > last;
            let repeated = !seen.insert(sequence);
            if fresh {
                last = sequence;
            }
            // Gaps: numbers after the stream's first one, up to the last, that never came.
            let want_gaps = (first..=last).filter(|n| !seen.contains(n)).count() as u64;
            let known = [0, 90, 180, 270].contains(&h.heading);
            let want = if h.layout_version != LAYOUT_VERSION {
                Err(Refusal::Layout)
            } else if !fresh {
                Err(Refusal::Sequence)
            } else if h.width != W || len != BYTES {
                Err(Refusal::Size)
            } else if h.heading != HEADING_UNKNOWN && !known {
                Err(Refusal::Heading)
            } else if run.is_none() {
                Ok(Accepted::Idle)
            } else if h.timestamp_ns > NOW + FUTURE_TOLERANCE_NS || NOW - h.timestamp_ns.min(NOW) > 2_000_000_000 || h.timestamp_ns < run.unwrap().not_before_ns {
                Err(Refusal::Stale)
            } else {
                Ok(Accepted::Valid { heading_mismatch: known && h.heading != run.unwrap().heading.degrees() as u32 })
            };
            let got = g.check(&h, camera, len, NOW, run, &mut gaps);
            assert_eq!(got.as_ref().map_err(|r| r.why).copied(), want, "{h:?} len {len} run {run:?} (repeated {repeated})");
            if let Err(r) = &got {
                assert!(!r.message.as_str().is_empty());
            }
            // Gaps of earlier streams stay counted: compare this stream's share.
            if origin == Some(camera) && seen.len() == 1 {
                gaps = want_gaps;
            }
            assert_eq!(gaps, want_gaps, "gap count after {h:?}");
        }
    }

    #[test]
    fn sequence_numbers_jumping_to_the_top_saturate_the_gap_count() {
        let (mut g, mut gaps) = (gate(), 0);
        assert_eq!(check(&mut g, header(1, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(check(&mut g, header(u64::MAX - 1, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(gaps, u64::MAX - 3);
        assert_eq!(check(&mut g, header(1, 0), Some(Window { steps: 0, not_before_ns: 0, heading: Heading::North }), &mut gaps).unwrap_err().0, Refusal::Sequence);
        g.reset();
        assert_eq!(check(&mut g, header(1, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(check(&mut g, header(u64::MAX, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(gaps, u64::MAX, "saturates, does not wrap");
    }

    #[test]
    fn a_stream_counts_as_gaps_only_numbers_that_never_came() {
        let mut s = Stream::<u32>::default();
        assert_eq!(s.receive(7), Seq::New { skipped: 0 }, "any first number");
        assert_eq!(s.receive(8), Seq::New { skipped: 0 });
        assert_eq!(s.receive(8), Seq::Repeated { last: 8 });
        assert_eq!(s.receive(11), Seq::New { skipped: 2 });
        assert_eq!(s.receive(10), Seq::Late { last: 11, filled: true });
        assert_eq!(s.receive(10), Seq::Late { last: 11, filled: false }, "10 came once already");
        assert_eq!(s.receive(8), Seq::Late { last: 11, filled: false }, "8 was never a gap");
        assert_eq!(s.receive(9), Seq::Late { last: 11, filled: true });
        // A jump past the 64-number window: the skipped numbers count, the window holds the last 64.
        assert_eq!(s.receive(211), Seq::New { skipped: 199 });
        assert_eq!(s.receive(147), Seq::Late { last: 211, filled: true });
        assert_eq!(s.receive(146), Seq::Late { last: 211, filled: false }, "outside the window: not taken back");
        assert_eq!(s.receive(u64::MAX), Seq::New { skipped: u64::MAX - 212 });
        assert_eq!(s.receive(0), Seq::Late { last: u64::MAX, filled: false });
    }

    #[test]
    fn a_well_formed_frame_set_is_valid_while_an_instruction_runs_and_idle_otherwise() {
        let (mut g, mut gaps) = (gate(), 0);
        assert_eq!(check(&mut g, header(1, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(check(&mut g, header(2, 0), running(), &mut gaps), VALID);
        // Known headings: the navigator's is no mismatch, another is one (acted on anyway).
        assert_eq!(check(&mut g, FrameHeader { heading: 90, ..header(3, 0) }, running(), &mut gaps), VALID);
        assert_eq!(check(&mut g, FrameHeader { heading: 270, ..header(4, 0) }, running(), &mut gaps), Ok(Accepted::Valid { heading_mismatch: true }));
        assert_eq!(check(&mut g, FrameHeader { heading: 270, ..header(5, 0) }, None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(gaps, 0);
        assert_eq!(g.frame_bytes(), BYTES);
    }

    #[test]
    fn each_refusal_names_its_reason() {
        let (mut g, mut gaps) = (gate(), 0);
        let run = running();
        assert_eq!(check(&mut g, FrameHeader { layout_version: 99, ..header(1, 0) }, run, &mut gaps), refused(Refusal::Layout, "layout version 99, this daemon reads 1"));
        assert_eq!(check(&mut g, FrameHeader { width: 8, height: 8, ..header(2, 0) }, run, &mut gaps), refused(Refusal::Size, "8x8 with 3072 bytes, the model needs 4 views of 16x16x3 = 3072 bytes"));
        assert_eq!(verdict(g.check(&header(3, 0), 1, BYTES - 1, NOW, run, &mut gaps)), refused(Refusal::Size, "16x16 with 3071 bytes, the model needs 4 views of 16x16x3 = 3072 bytes"));
        assert_eq!(check(&mut g, FrameHeader { heading: 45, ..header(4, 0) }, run, &mut gaps), refused(Refusal::Heading, "heading 45 is not 0, 90, 180, 270 or unknown"));
        assert_eq!(check(&mut g, FrameHeader { heading: 360, ..header(5, 0) }, None, &mut gaps), refused(Refusal::Heading, "heading 360 is not 0, 90, 180, 270 or unknown"), "refused also when idle");
        assert_eq!(check(&mut g, header(6, 2_500_000_000), run, &mut gaps), refused(Refusal::Stale, "captured 2500.0 ms ago (max 2000 ms)"));
        assert_eq!(check(&mut g, header(7, 1_000_500_000), run, &mut gaps), refused(Refusal::Stale, "captured 0.500 ms before the instruction was accepted"));
        let acted = Some(Window { steps: 3, ..run.unwrap() });
        assert_eq!(check(&mut g, header(8, 1_000_250_000), acted, &mut gaps), refused(Refusal::Stale, "captured 0.250 ms before the last action was published"));
        // Age and capture time are not looked at while no instruction runs.
        assert_eq!(check(&mut g, header(9, 10_000_000_000), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(check(&mut g, FrameHeader { heading: 65_536 + 90, ..header(10, 0) }, None, &mut gaps), refused(Refusal::Heading, "heading 65626 is not 0, 90, 180, 270 or unknown"), "not wrapped into 90");
        assert_eq!(gaps, 0, "refused frame sets are received: no gap");
    }

    #[test]
    fn the_first_failing_check_names_the_refusal() {
        let (mut g, mut gaps) = (gate(), 0);
        let bad = FrameHeader { layout_version: 2, width: 8, heading: 45, ..header(1, 10_000_000_000) };
        assert_eq!(check(&mut g, bad, running(), &mut gaps).unwrap_err().0, Refusal::Layout);
        assert_eq!(check(&mut g, FrameHeader { sequence: 1, ..bad }, running(), &mut gaps).unwrap_err().0, Refusal::Layout, "layout before sequence");
        let bad = FrameHeader { layout_version: LAYOUT_VERSION, ..bad };
        assert_eq!(check(&mut g, bad, running(), &mut gaps).unwrap_err().0, Refusal::Sequence, "sequence before size");
        assert_eq!(check(&mut g, FrameHeader { sequence: 2, ..bad }, running(), &mut gaps).unwrap_err().0, Refusal::Size, "size before heading");
        let bad = FrameHeader { sequence: 3, width: W, ..bad };
        assert_eq!(check(&mut g, bad, running(), &mut gaps).unwrap_err().0, Refusal::Heading, "heading before age");
    }

    #[test]
    fn the_future_is_tolerated_up_to_one_millisecond() {
        let (mut g, mut gaps) = (gate(), 0);
        let ahead = |seq, ns| FrameHeader { timestamp_ns: NOW + ns, ..header(seq, 0) };
        assert_eq!(check(&mut g, ahead(1, FUTURE_TOLERANCE_NS), running(), &mut gaps), VALID, "exactly the tolerance");
        assert_eq!(
            check(&mut g, ahead(2, FUTURE_TOLERANCE_NS + 1), running(), &mut gaps),
            refused(Refusal::Stale, "timestamp 1000001000001 ns is 1.000 ms in the future (now 1000000000000; CLOCK_MONOTONIC, tolerance 1 ms)")
        );
        assert_eq!(check(&mut g, ahead(3, 500_000_000), running(), &mut gaps).unwrap_err().1, "timestamp 1000500000000 ns is 500.000 ms in the future (now 1000000000000; CLOCK_MONOTONIC, tolerance 1 ms)");
        // Idle: not looked at.
        assert_eq!(check(&mut g, ahead(4, 5_000_000_000), None, &mut gaps), Ok(Accepted::Idle));
    }

    #[test]
    fn repeated_late_and_filled_numbers_are_refused_and_gaps_follow() {
        let (mut g, mut gaps) = (gate(), 0);
        let run = running();
        assert_eq!(check(&mut g, header(5, 0), run, &mut gaps), VALID, "any first number");
        assert_eq!(check(&mut g, header(5, 0), run, &mut gaps), refused(Refusal::Sequence, "repeated sequence number 5 (last was 5)"));
        assert_eq!(check(&mut g, header(8, 0), run, &mut gaps), VALID);
        assert_eq!(gaps, 2, "6 and 7 never came");
        assert_eq!(check(&mut g, header(7, 0), run, &mut gaps), refused(Refusal::Sequence, "old sequence number 7 (last was 8); it had been counted as a gap and no longer is"));
        assert_eq!(gaps, 1, "7 came late: taken back");
        assert_eq!(check(&mut g, header(7, 0), run, &mut gaps), refused(Refusal::Sequence, "old sequence number 7 (last was 8)"));
        assert_eq!(check(&mut g, header(4, 0), run, &mut gaps), refused(Refusal::Sequence, "old sequence number 4 (last was 8)"));
        assert_eq!(gaps, 1);
        // A late gap refused for another reason still fills it; a refused new number is no gap.
        assert_eq!(check(&mut g, FrameHeader { layout_version: 9, ..header(6, 0) }, run, &mut gaps).unwrap_err().0, Refusal::Layout);
        assert_eq!(gaps, 0);
        assert_eq!(check(&mut g, header(20, 10_000_000_000), run, &mut gaps).unwrap_err().0, Refusal::Stale);
        assert_eq!(check(&mut g, header(21, 0), run, &mut gaps), VALID);
        assert_eq!(gaps, 11, "9..=19");
    }

    #[test]
    fn a_new_camera_or_a_reset_starts_a_new_stream() {
        let (mut g, mut gaps) = (gate(), 0);
        assert_eq!(check(&mut g, header(100, 0), None, &mut gaps), Ok(Accepted::Idle));
        // Camera 2 may start anywhere, lower too: no refusal, no gap.
        assert_eq!(verdict(g.check(&header(3, 0), 2, BYTES, NOW, None, &mut gaps)), Ok(Accepted::Idle));
        assert_eq!(verdict(g.check(&header(3, 0), 2, BYTES, NOW, None, &mut gaps)).unwrap_err().1, "repeated sequence number 3 (last was 3)");
        // Back to camera 1: a new stream again (its old numbers are forgotten).
        assert_eq!(check(&mut g, header(50, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(check(&mut g, header(52, 0), None, &mut gaps), Ok(Accepted::Idle));
        assert_eq!(gaps, 1);
        g.reset();
        assert_eq!(check(&mut g, header(1, 0), None, &mut gaps), Ok(Accepted::Idle), "after a reset any number");
        assert_eq!(gaps, 1, "a reset keeps the count");
    }
}
