//! The SAIL data and the rules of the world, checked against the facts DESIGN.md states.

use sailnav::sail::{sail_dir, Edge, Floor, Item, Map, Node, Sail, Wall, MAP_NAMES};
use sailnav::pose::{Heading, Pose};
use sailnav::world::{self, can_move, gold_actions, replay, step, Action, MoveError, Split};

/// A pose with its heading in degrees, as the SAIL files write it.
fn pose(x: i32, y: i32, degrees: u16) -> Pose {
    Pose::new(x, y, Heading::from_degrees(degrees).unwrap())
}

fn sail() -> Sail {
    Sail::load(&sail_dir(None)).expect("SAIL data at ../shared/sail (or SAIL_DIR)")
}

#[test]
fn map_and_instruction_counts_match_design() {
    let s = sail();
    let expect = [("grid", 28, 40, 874), ("jelly", 38, 41, 1293), ("l", 34, 40, 1070)];
    for (m, &(name, nodes, edges, ins)) in expect.iter().enumerate() {
        assert_eq!(s.maps[m].name, name);
        assert_eq!(s.maps[m].nodes.len(), nodes, "{name} nodes");
        assert_eq!(s.maps[m].edges.len(), edges, "{name} edges");
        assert_eq!(s.instructions[m].len(), ins, "{name} instructions");
    }
    assert_eq!(s.instructions.iter().map(Vec::len).sum::<usize>(), 3237);
}

/// Is `sub` a subsequence of `seq`?
fn subsequence(sub: &[Pose], seq: &[Pose]) -> bool {
    let mut it = seq.iter();
    sub.iter().all(|p| it.any(|q| q == p))
}

#[test]
fn all_3237_gold_paths_replay() {
    let s = sail();
    let mut ok = 0;
    let mut failures = Vec::new();
    for (m, map) in s.maps.iter().enumerate() {
        for ins in &s.instructions[m] {
            let acts = match gold_actions(map, ins) {
                Ok(a) => a,
                Err(e) => {
                    failures.push(e.to_string());
                    continue;
                }
            };
            assert_eq!(acts.last(), Some(&Action::Stop), "{}: gold ends with STOP", ins.id);
            assert_eq!(acts.iter().filter(|&&a| a == Action::Stop).count(), 1);
            let poses = replay(map, ins.path[0], &acts).unwrap_or_else(|e| panic!("{}: gold actions illegal: {e}", ins.id));
            // Replay visits exactly the path; a 180° turn in place adds one intermediate pose.
            if subsequence(&ins.path, &poses) && poses.last() == ins.path.last() && poses.len() <= ins.path.len() + 1 {
                ok += 1;
            } else {
                failures.push(format!("{}: replay {:?} != path {:?}", ins.id, poses, ins.path));
            }
        }
    }
    assert!(failures.is_empty(), "{} do not replay:\n{}", failures.len(), failures.join("\n"));
    assert_eq!(ok, 3237);
}

/// A hand-made map:  (0,0) - (1,0)
///                     |
///                   (0,1)
fn tiny() -> Map {
    let nodes = vec![Node { x: 0, y: 0, item: Item::Sofa }, Node { x: 1, y: 0, item: Item::Empty }, Node { x: 0, y: 1, item: Item::Lamp }];
    let edges = vec![
        Edge { a: 0, b: 1, wall: Wall::Fish, floor: Floor::Wood },
        Edge { a: 0, b: 2, wall: Wall::Tower, floor: Floor::Grass },
    ];
    Map::new("grid", nodes, edges).unwrap()
}

#[test]
fn turns_add_and_subtract_90_degrees() {
    let m = tiny();
    for h in [0u16, 90, 180, 270] {
        let p = pose(0, 0, h);
        assert_eq!(step(&m, p, Action::Right).unwrap(), pose(0, 0, (h + 90) % 360));
        assert_eq!(step(&m, p, Action::Left).unwrap(), pose(0, 0, (h + 270) % 360));
        assert_eq!(step(&m, p, Action::Stop).unwrap(), p);
    }
    // Four RIGHTs (or LEFTs) come back to the start.
    let mut p = pose(0, 0, 90);
    for _ in 0..4 {
        p = step(&m, p, Action::Left).unwrap();
    }
    assert_eq!(p, pose(0, 0, 90));
}

#[test]
fn move_follows_edges_in_the_heading_convention() {
    let m = tiny();
    // 90 faces +x, 180 faces +y (down), 0 faces -y, 270 faces -x.
    assert_eq!(step(&m, pose(0, 0, 90), Action::Move).unwrap(), pose(1, 0, 90));
    assert_eq!(step(&m, pose(0, 0, 180), Action::Move).unwrap(), pose(0, 1, 180));
    assert_eq!(step(&m, pose(1, 0, 270), Action::Move).unwrap(), pose(0, 0, 270));
    assert_eq!(step(&m, pose(0, 1, 0), Action::Move).unwrap(), pose(0, 0, 0));
    assert!(can_move(&m, pose(0, 0, 90)));
    // No edge: (0,0) facing -y or -x, (1,0) facing +y (no node (1,1)), and (1,0)-(0,1) is diagonal.
    for p in [pose(0, 0, 0), pose(0, 0, 270), pose(1, 0, 180), pose(1, 0, 90), pose(0, 1, 90)] {
        assert!(!can_move(&m, p), "{p}");
        assert_eq!(step(&m, p, Action::Move), Err(MoveError::NoEdgeAhead(p)));
    }
    // Off the map.
    let off = pose(5, 5, 0);
    assert_eq!(step(&m, off, Action::Left), Err(MoveError::OffMap(off)));
}

#[test]
fn move_is_legal_exactly_where_an_edge_leaves_on_the_real_maps() {
    for map in &sail().maps {
        for n in &map.nodes {
            for h in [0u16, 90, 180, 270] {
                let (dx, dy) = match h {
                    0 => (0, -1),
                    90 => (1, 0),
                    180 => (0, 1),
                    _ => (-1, 0),
                };
                let expect = map.edges.iter().any(|e| {
                    let (a, b) = (&map.nodes[e.a], &map.nodes[e.b]);
                    ((a.x, a.y) == (n.x, n.y) && (b.x, b.y) == (n.x + dx, n.y + dy)) || ((b.x, b.y) == (n.x, n.y) && (a.x, a.y) == (n.x + dx, n.y + dy))
                });
                let p = pose(n.x, n.y, h);
                assert_eq!(can_move(map, p), expect, "{} {p}", map.name);
                match step(map, p, Action::Move) {
                    Ok(q) => assert!(expect && q == pose(n.x + dx, n.y + dy, h)),
                    Err(e) => assert!(!expect && e == MoveError::NoEdgeAhead(p)),
                }
            }
        }
    }
}

#[test]
fn replay_stops_at_stop() {
    let m = tiny();
    let start = pose(0, 0, 90);
    let poses = replay(&m, start, &[Action::Move, Action::Stop, Action::Move]).unwrap();
    assert_eq!(poses, vec![start, pose(1, 0, 90)]);
    assert_eq!(replay(&m, start, &[Action::Move, Action::Move]), Err(MoveError::NoEdgeAhead(pose(1, 0, 90))));
}

#[test]
fn split_sizes_follow_the_protocol() {
    // The splits eval, drive and bench run (dataset::split_episodes), against the protocol: dev
    // is the first half of the held-out map's instructions in file order, test the rest, and
    // train is the other two maps whole.
    let s = sail();
    let ids = |m: usize| s.instructions[m].iter().map(|i| i.id.clone()).collect::<Vec<_>>();
    let expect = [("grid", 437, 437, 1293 + 1070), ("jelly", 646, 647, 874 + 1070), ("l", 535, 535, 874 + 1293)];
    for &(held, dev, test, train) in &expect {
        let split = |sp| sailnav::dataset::split_episodes(&s, held, sp).unwrap();
        let (d, t, tr) = (split(Split::Dev), split(Split::Test), split(Split::Train));
        assert_eq!((d.len(), t.len(), tr.len()), (dev, test, train), "fold {held}");
        let hm = MAP_NAMES.iter().position(|m| *m == held).unwrap();
        let held_ids = ids(hm);
        assert!(d.iter().map(|e| &e.id).eq(held_ids[..dev].iter()), "fold {held}: dev is the first half in file order");
        assert!(t.iter().map(|e| &e.id).eq(held_ids[dev..].iter()), "fold {held}: test is the rest");
        assert!(d.iter().chain(&t).all(|e| e.map == held));
        let others: Vec<String> = (0..3).filter(|&m| m != hm).flat_map(ids).collect();
        assert!(tr.iter().map(|e| &e.id).eq(others.iter()), "fold {held}: train is the other maps whole");
    }
}

#[test]
fn success_needs_position_and_heading() {
    let goal = pose(3, 4, 90);
    assert!(world::success(pose(3, 4, 90), goal));
    assert!(!world::success(pose(3, 4, 180), goal));
    assert!(world::position_success(pose(3, 4, 180), goal));
    assert!(!world::position_success(pose(3, 5, 90), goal));
}
