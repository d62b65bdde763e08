//! The rules of moving in a SAIL map: the four actions, gold action sequences, the
//! evaluation protocol's splits and the success test.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::pose::Pose;
use crate::sail::{Instruction, Map};

/// The four actions, in the order of the model's outputs (fixed by the ONNX contract).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
#[repr(u8)]
pub enum Action {
    Move = 0,
    Left = 1,
    Right = 2,
    Stop = 3,
}

impl Action {
    pub const ALL: [Action; 4] = [Action::Move, Action::Left, Action::Right, Action::Stop];
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }
    pub fn name(self) -> &'static str {
        ["MOVE", "LEFT", "RIGHT", "STOP"][self.index()]
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MoveError {
    #[error("pose {0} is not at a node of the map")]
    OffMap(Pose),
    #[error("MOVE from {0}: no hallway leaves this node in that direction")]
    NoEdgeAhead(Pose),
}

/// Whether MOVE is legal at `pose`: an edge leaves its node in its heading.
pub fn can_move(map: &Map, pose: Pose) -> bool {
    map.edge_ahead(pose.x, pose.y, pose.heading).is_some()
}

/// The pose after `action`. STOP leaves the pose unchanged.
pub fn step(map: &Map, pose: Pose, action: Action) -> Result<Pose, MoveError> {
    if map.node_at(pose.x, pose.y).is_none() {
        return Err(MoveError::OffMap(pose));
    }
    Ok(match action {
        Action::Move => {
            let (_, b) = map.edge_ahead(pose.x, pose.y, pose.heading).ok_or(MoveError::NoEdgeAhead(pose))?;
            Pose::new(map.nodes[b].x, map.nodes[b].y, pose.heading)
        }
        Action::Left => pose.turned_left(),
        Action::Right => pose.turned_right(),
        Action::Stop => pose,
    })
}

/// Applies actions from `start` up to and including the first STOP; returns every pose visited
/// (start included, one per non-STOP action).
pub fn replay(map: &Map, start: Pose, actions: &[Action]) -> Result<Vec<Pose>, MoveError> {
    let mut poses = vec![start];
    let mut pose = start;
    for &a in actions {
        if a == Action::Stop {
            break;
        }
        pose = step(map, pose, a)?;
        poses.push(pose);
    }
    Ok(poses)
}

#[derive(Debug, Clone, thiserror::Error)]
#[error("instruction {id} on {map}: path step {index} {from} -> {to}: {why}")]
pub struct GoldError {
    pub id: String,
    pub map: &'static str,
    pub index: usize,
    pub from: Pose,
    pub to: Pose,
    pub why: String,
}

/// The gold action sequence of an instruction's path, STOP included.
///
/// A 180° turn in place (one instance in Jelly) becomes RIGHT, RIGHT: the path skips the
/// intermediate pose, but no single action turns by 180°.
pub fn gold_actions(map: &Map, ins: &Instruction) -> Result<Vec<Action>, GoldError> {
    let mut actions = Vec::with_capacity(ins.path.len() + 1);
    let err = |index: usize, why: String| GoldError {
        id: ins.id.clone(),
        map: ins.map,
        index,
        from: ins.path[index],
        to: ins.path[index + 1],
        why,
    };
    if map.node_at(ins.path[0].x, ins.path[0].y).is_none() {
        return Err(GoldError { id: ins.id.clone(), map: ins.map, index: 0, from: ins.path[0], to: ins.path[0], why: "start is not a node of the map".into() });
    }
    for (i, w) in ins.path.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        if a.same_position(b) {
            match a.heading.right_turns_to(b.heading) {
                1 => actions.push(Action::Right),
                3 => actions.push(Action::Left),
                2 => actions.extend([Action::Right, Action::Right]),
                _ => return Err(err(i, "the pose does not change".into())),
            }
        } else {
            if a.heading != b.heading {
                return Err(err(i, "moves and turns in one step".into()));
            }
            match step(map, a, Action::Move) {
                Ok(p) if p == b => actions.push(Action::Move),
                Ok(p) => return Err(err(i, format!("MOVE reaches {p}, not the next pose"))),
                Err(e) => return Err(err(i, e.to_string())),
            }
        }
    }
    actions.push(Action::Stop);
    Ok(actions)
}

/// One instance ready for training and evaluation: an instruction with its gold actions.
#[derive(Clone, Debug, Serialize)]
pub struct Episode {
    pub id: String,
    pub map: &'static str,
    pub text: String,
    pub start: Pose,
    pub goal: Pose,
    pub actions: Vec<Action>,
}

impl Episode {
    pub fn from_instruction(map: &Map, ins: &Instruction) -> Result<Episode, GoldError> {
        let actions = gold_actions(map, ins)?;
        Ok(Episode { id: ins.id.clone(), map: ins.map, text: ins.text.clone(), start: ins.path[0], goal: *ins.path.last().unwrap(), actions })
    }
}

/// Which part of the protocol an instance belongs to in one fold.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Dev,
    Test,
}

impl Split {
    pub fn parse(s: &str) -> Option<Split> {
        match s {
            "train" => Some(Split::Train),
            "dev" => Some(Split::Dev),
            "test" => Some(Split::Test),
            _ => None,
        }
    }
}

/// The paper's protocol for the fold that holds out `heldout`: the two other maps train; the
/// held-out map's instances, in file order, split into a first half (dev, `n / 2` of them) and
/// a second half (test, the rest).
pub fn split_of(heldout: &str, map: &str, index: usize, n_in_map: usize) -> Split {
    if map != heldout {
        Split::Train
    } else if index < n_in_map / 2 {
        Split::Dev
    } else {
        Split::Test
    }
}

/// The paper's success test: final position and heading equal the gold final pose.
pub fn success(final_pose: Pose, goal: Pose) -> bool {
    final_pose == goal
}

/// Position-only success, as other papers report it.
pub fn position_success(final_pose: Pose, goal: Pose) -> bool {
    final_pose.same_position(goal)
}
