//! The bounded beam of DESIGN.md, in fixed memory: heapless containers sized by `MAX_BEAM`
//! hypotheses and `MAX_STEPS` actions. K = 1 is greedy decoding.
//!
//! The same spec is implemented in `export/beam.py`; fixtures demand identical answers.

use std::cmp::Ordering;

use anyhow::Result;
use heapless::Vec as HVec;

use crate::pose::Pose;
use crate::sail::Map;
use crate::world::{self, Action};

/// Capacity of the beam: the widest beam a model can be loaded with.
pub const MAX_BEAM: usize = 16;
/// Capacity of an action sequence (the contract's max steps is 30).
pub const MAX_STEPS: usize = 32;

pub type Actions = HVec<Action, MAX_STEPS>;

/// One hypothesis. Its recurrent state lives in the scorer, in the row of its beam index.
#[derive(Clone, Debug)]
pub struct Hyp {
    pub pose: Pose,
    pub prev: Option<Action>,
    /// Summed log-probability of `actions`, in f32 and in path order, as `export/beam.py`.
    pub score: f32,
    pub actions: Actions,
    pub finished: bool,
}

/// What the beam knows of the world: the map (MOVE needs an edge ahead) or nothing (a robot
/// without a world model: MOVE is always allowed and the position is dead-reckoned).
#[derive(Clone, Copy)]
pub enum World<'a> {
    Known(&'a Map),
    Unknown,
}

impl World<'_> {
    pub fn can_move(&self, pose: Pose) -> bool {
        match self {
            World::Known(map) => world::can_move(map, pose),
            World::Unknown => true,
        }
    }

    pub fn step(&self, pose: Pose, action: Action) -> Pose {
        match self {
            World::Known(map) => world::step(map, pose, action).expect("MOVE is masked where illegal"),
            World::Unknown => match action {
                Action::Move => pose.ahead(),
                Action::Left => pose.turned_left(),
                Action::Right => pose.turned_right(),
                Action::Stop => pose,
            },
        }
    }
}

/// The model side of the beam: scores hypotheses and keeps their recurrent states.
pub trait Scorer {
    /// Writes the log-probabilities (MOVE, LEFT, RIGHT, STOP) of every unfinished hypothesis of
    /// `beam` into `out[i]` (`i` = beam index), given each one's own pose.
    fn score(&mut self, beam: &[Hyp], out: &mut [[f32; 4]]) -> Result<()>;
    /// The next beam: row `j` takes the state the last `score` produced for old index
    /// `parents[j]`.
    fn reorder(&mut self, parents: &[usize]);
}

#[derive(Clone, Copy, Debug)]
struct Candidate {
    score: f32,
    /// Position in the candidate walk: hypothesis index first, then action order; the tie-break.
    order: u16,
    parent: u8,
    action: Option<Action>,
}

/// The beam's containers, allocated once.
pub struct Beam {
    pub width: usize,
    pub max_steps: usize,
    hyps: HVec<Hyp, MAX_BEAM>,
    next: HVec<Hyp, MAX_BEAM>,
    candidates: HVec<Candidate, { 4 * MAX_BEAM }>,
    parents: HVec<usize, MAX_BEAM>,
    log_probs: [[f32; 4]; MAX_BEAM],
    rounds: usize,
}

impl Beam {
    pub fn new(width: usize, max_steps: usize) -> Beam {
        assert!((1..=MAX_BEAM).contains(&width), "beam width {width} is outside 1..={MAX_BEAM}");
        assert!((1..=MAX_STEPS).contains(&max_steps), "max steps {max_steps} is outside 1..={MAX_STEPS}");
        Beam {
            width,
            max_steps,
            hyps: HVec::new(),
            next: HVec::new(),
            candidates: HVec::new(),
            parents: HVec::new(),
            log_probs: [[0.0; 4]; MAX_BEAM],
            rounds: 0,
        }
    }

    /// Starts over with one hypothesis at `start`.
    pub fn reset(&mut self, start: Pose) {
        self.hyps.clear();
        let _ = self.hyps.push(Hyp { pose: start, prev: None, score: 0.0, actions: HVec::new(), finished: false });
        self.rounds = 0;
    }

    /// Starts over with one hypothesis at `pose` that has already taken `prev`.
    pub fn reset_to(&mut self, pose: Pose, prev: Option<Action>) {
        self.reset(pose);
        self.hyps[0].prev = prev;
    }

    pub fn hyps(&self) -> &[Hyp] {
        &self.hyps
    }

    pub fn rounds(&self) -> usize {
        self.rounds
    }

    pub fn done(&self) -> bool {
        self.rounds >= self.max_steps || self.hyps.iter().all(|h| h.finished) || self.settled()
    }

    /// The answer can no longer change: the best hypothesis (the beam is sorted) has finished and
    /// scores strictly above every unfinished one. Scores only fall as actions are added (the
    /// decoder's outputs are log-softmax, ≤ 0), so no unfinished hypothesis can end at or above
    /// it and it keeps its place: running on until the K best have all finished (DESIGN.md)
    /// gives the same answer, after more rounds.
    fn settled(&self) -> bool {
        match (self.hyps.first(), self.hyps.iter().find(|h| !h.finished)) {
            (Some(best), Some(open)) => best.finished && best.score > open.score,
            _ => false,
        }
    }

    /// One round: score, expand, keep the K best. Returns whether the search is over.
    pub fn round(&mut self, scorer: &mut dyn Scorer, world: World) -> Result<bool> {
        if self.done() {
            return Ok(true);
        }
        scorer.score(&self.hyps, &mut self.log_probs[..self.hyps.len()])?;
        self.candidates.clear();
        let mut order = 0u16;
        for (i, h) in self.hyps.iter().enumerate() {
            if h.finished {
                let _ = self.candidates.push(Candidate { score: h.score, order, parent: i as u8, action: None });
                order += 4;
                continue;
            }
            let legal_move = world.can_move(h.pose);
            for a in Action::ALL {
                if a != Action::Move || legal_move {
                    let score = h.score + self.log_probs[i][a.index()];
                    let _ = self.candidates.push(Candidate { score, order: order + a.index() as u16, parent: i as u8, action: Some(a) });
                }
            }
            order += 4;
        }
        // An unstable sort on a total key is a stable sort by score, and needs no buffer.
        self.candidates.sort_unstable_by(|a, b| match b.score.total_cmp(&a.score) {
            Ordering::Equal => a.order.cmp(&b.order),
            o => o,
        });
        self.candidates.truncate(self.width);
        self.next.clear();
        self.parents.clear();
        for c in &self.candidates {
            let parent = &self.hyps[c.parent as usize];
            let hyp = match c.action {
                None => parent.clone(),
                Some(a) => {
                    let mut actions = parent.actions.clone();
                    let _ = actions.push(a);
                    Hyp { pose: world.step(parent.pose, a), prev: Some(a), score: c.score, actions, finished: a == Action::Stop }
                }
            };
            let _ = self.next.push(hyp);
            let _ = self.parents.push(c.parent as usize);
        }
        scorer.reorder(&self.parents);
        std::mem::swap(&mut self.hyps, &mut self.next);
        self.rounds += 1;
        Ok(self.done())
    }

    /// The answer: the best finished hypothesis, else the best unfinished one. The beam is kept
    /// sorted, so that is the first finished one, else the first.
    pub fn answer(&self) -> &Hyp {
        self.hyps.iter().find(|h| h.finished).unwrap_or(&self.hyps[0])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::Heading;

    /// Log-probabilities that depend only on the actions taken so far.
    struct Table(fn(&[Action]) -> [f32; 4]);

    impl Scorer for Table {
        fn score(&mut self, beam: &[Hyp], out: &mut [[f32; 4]]) -> Result<()> {
            for (i, h) in beam.iter().enumerate() {
                if !h.finished {
                    out[i] = (self.0)(&h.actions);
                }
            }
            Ok(())
        }
        fn reorder(&mut self, _parents: &[usize]) {}
    }

    fn decode(width: usize, world: World, table: fn(&[Action]) -> [f32; 4]) -> (Vec<Action>, f32) {
        let (actions, score, _) = search(width, world, table);
        (actions, score)
    }

    /// The answer's actions and score, and the rounds the search took.
    fn search(width: usize, world: World, table: fn(&[Action]) -> [f32; 4]) -> (Vec<Action>, f32, usize) {
        let mut beam = Beam::new(width, 30);
        beam.reset(Pose::new(0, 0, Heading::East));
        while !beam.round(&mut Table(table), world).unwrap() {}
        (beam.answer().actions.to_vec(), beam.answer().score, beam.rounds())
    }

    // LEFT looks best first but leads nowhere good; MOVE then STOP is better overall.
    fn trap(a: &[Action]) -> [f32; 4] {
        match a {
            [] => [-2.5, -0.1, -5.0, -5.0],
            [Action::Left] => [-4.0, -4.0, -4.0, -3.0],
            [Action::Move] => [-6.0, -6.0, -6.0, -0.01],
            _ => [-9.0, -9.0, -9.0, -9.0],
        }
    }

    #[test]
    fn beam_recovers_from_the_greedy_trap() {
        use Action::*;
        let (greedy, gs) = decode(1, World::Unknown, trap);
        assert_eq!(greedy, [Left, Stop]);
        assert!((gs - (-3.1)).abs() < 1e-6);
        let (beam, bs) = decode(2, World::Unknown, trap);
        assert_eq!(beam, [Move, Stop]);
        assert!((bs - (-2.51)).abs() < 1e-6);
    }

    #[test]
    fn ties_go_to_the_lower_hypothesis_then_the_action_order() {
        use Action::*;
        // Every action equally likely: K = 4 keeps all four, and the STOP at -1 stays best.
        let (a, _) = decode(4, World::Unknown, |_| [-1.0; 4]);
        assert_eq!(a, [Stop]);
        // K = 3 keeps MOVE, LEFT, RIGHT (action order) and never sees STOP: the search runs to
        // max steps and the first hypothesis, all MOVEs, is the answer.
        let (a, _) = decode(3, World::Unknown, |_| [-1.0; 4]);
        assert_eq!(a, [Move; 30]);
        // MOVE and RIGHT tie first; MOVE is earlier in the action order.
        let (a, _) = decode(1, World::Unknown, |a| if a.is_empty() { [-0.5, -2.0, -0.5, -3.0] } else { [-5.0, -5.0, -5.0, -0.1] });
        assert_eq!(a, [Move, Stop]);
    }

    #[test]
    fn move_is_masked_without_an_edge_ahead() {
        use crate::sail::{Edge, Floor, Item, Node, Wall};
        // Two nodes joined along x; at (0,0) facing 0 (−y) there is no hallway.
        let nodes = vec![Node { x: 0, y: 0, item: Item::Empty }, Node { x: 1, y: 0, item: Item::Empty }];
        let map = Map::new("grid", nodes, vec![Edge { a: 0, b: 1, wall: Wall::Fish, floor: Floor::Wood }]).unwrap();
        let mut beam = Beam::new(4, 30);
        beam.reset(Pose::new(0, 0, Heading::North));
        let wants_move = |a: &[Action]| if a.is_empty() { [-0.1, -3.0, -3.0, -3.0] } else { [-5.0, -5.0, -5.0, -0.01] };
        while !beam.round(&mut Table(wants_move), World::Known(&map)).unwrap() {}
        let best = beam.answer();
        assert!(!best.actions.starts_with(&[Action::Move]), "MOVE into a wall: {:?}", best.actions);
        // Facing +x the edge exists and MOVE is taken.
        beam.reset(Pose::new(0, 0, Heading::East));
        while !beam.round(&mut Table(wants_move), World::Known(&map)).unwrap() {}
        assert_eq!(beam.answer().actions[0], Action::Move);
        assert_eq!(beam.answer().pose.x, 1);
    }

    #[test]
    fn the_search_ends_once_the_best_finished_hypothesis_cannot_be_overtaken() {
        use Action::*;
        // After two rounds MOVE, STOP (-0.15) is finished and first; the rest score -3.1 or less and
        // can only fall. Run on to the spec's end (the 4 best all finished), the MOVEs and LEFTs that
        // win every tie would keep the beam open to max steps, for the same answer.
        let (actions, score, rounds) = search(4, World::Unknown, |a| match a {
            [] => [-0.1, -3.0, -3.0, -2.0],
            [Move] => [-3.0, -3.0, -3.0, -0.05],
            _ => [-1.0; 4],
        });
        assert_eq!((actions.as_slice(), rounds), ([Move, Stop].as_slice(), 2));
        assert!((score - (-0.15)).abs() < 1e-6);
        // A finished best that only ties an unfinished one does not end the search: at round 2 MOVE,
        // STOP and LEFT, MOVE both score -2 (the finished one first, from the lower hypothesis); the
        // search ends at round 3, when LEFT, MOVE's children have fallen below it.
        let (actions, _, rounds) = search(2, World::Unknown, |a| match a {
            [] => [-1.0, -1.0, -9.0, -9.0],
            [Move] => [-9.0, -9.0, -9.0, -1.0],
            [Left] => [-1.0, -9.0, -9.0, -9.0],
            _ => [-1.0; 4],
        });
        assert_eq!((actions.as_slice(), rounds), ([Move, Stop].as_slice(), 3));
    }

    #[test]
    fn an_unfinished_search_stops_at_max_steps() {
        let mut beam = Beam::new(2, 5);
        beam.reset(Pose::new(0, 0, Heading::North));
        while !beam.round(&mut Table(|_| [-1.0, -0.1, -1.0, -9.0]), World::Unknown).unwrap() {}
        assert_eq!(beam.rounds(), 5);
        assert!(!beam.answer().finished);
        assert_eq!(beam.answer().actions.len(), 5);
    }
}
