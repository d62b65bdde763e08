//! The renderer: determinism, the heading convention, that floors, items and paintings show,
//! the scene labels, and the files `runtime render` writes.

use std::path::PathBuf;

use sailnav::render::{render_map_job, render_node_direction, render_pose, render_view, scene_label, SceneLabel};
use sailnav::sail::{load_map, sail_dir, Edge, Floor, Item, Map, Node, Wall, MAP_NAMES};
use sailnav::pose::{Heading, Pose};
use sha2::{Digest, Sha256};

fn jelly() -> Map {
    load_map(&sail_dir(None), "jelly").expect("SAIL data")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sailnav-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Mean RGB of a rectangle given as fractions of the frame.
fn patch_mean(rgb: &[u8], size: u32, x0: f32, x1: f32, y0: f32, y1: f32) -> [f32; 3] {
    let s = size as f32;
    let (mut acc, mut n) = ([0f32; 3], 0f32);
    for y in (y0 * s) as u32..(y1 * s) as u32 {
        for x in (x0 * s) as u32..(x1 * s) as u32 {
            let k = ((y * size + x) * 3) as usize;
            for c in 0..3 {
                acc[c] += rgb[k + c] as f32;
            }
            n += 1.0;
        }
    }
    acc.map(|a| a / n)
}

fn l1(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).abs() + (a[1] - b[1]).abs() + (a[2] - b[2]).abs()
}

/// Pixels whose colour differs by more than 24 (L1 over RGB) between two frames.
fn changed_pixels(a: &[u8], b: &[u8]) -> usize {
    a.chunks(3).zip(b.chunks(3)).filter(|(p, q)| p.iter().zip(q.iter()).map(|(x, y)| (*x as i32 - *y as i32).abs()).sum::<i32>() > 24).count()
}

/// The stored digest of jelly's node (18, 19) facing 90° at 64 × 64. It pins the exact bytes so
/// that any change to the renderer's geometry, textures or sampling fails here; it was computed
/// once from the committed renderer (whose frames were inspected by eye) and must be updated,
/// deliberately, with any intended change to how frames look. (Per-pixel code avoids libm, so
/// the digest holds on any IEEE-754 platform whose compiler does not fuse multiply-adds.)
const FRAME_SHA256: &str = "fad9c4f2d6ea8ee89c0f6e44b1a3ff3d985257e7fb74dc044b6d938e222363ab";

#[test]
fn frames_are_deterministic() {
    let map = jelly();
    let a = render_node_direction(&map, 18, 19, 90, 64);
    let b = render_node_direction(&map, 18, 19, 90, 64);
    assert_eq!(a.len(), 64 * 64 * 3);
    assert!(a == b, "two renders of the same view differ");
    // Continuous poses too.
    assert!(render_view(&map, 18.2, 19.05, 97.5, 48) == render_view(&map, 18.2, 19.05, 97.5, 48));
    assert_eq!(hex(&Sha256::digest(&a)), FRAME_SHA256, "frame bytes changed: update FRAME_SHA256 only if the change to the renderer is intended");
}

#[test]
fn resolution_is_a_parameter() {
    let map = jelly();
    for size in [1u32, 17, 64, 100] {
        assert_eq!(render_view(&map, 18.0, 19.0, 90.0, size).len(), (size * size * 3) as usize);
    }
}

#[test]
fn pose_views_are_front_left_back_right() {
    let map = jelly();
    let v = render_pose(&map, Pose::new(18, 19, Heading::East), 32);
    let d = |dir| render_node_direction(&map, 18, 19, dir, 32);
    assert!(v[0] == d(90) && v[1] == d(0) && v[2] == d(270) && v[3] == d(180));
}

/// (0,0) -(wood, fish)- (1,0) -(grass, tower)- (2,0), and (1,0) -(blue, butterfly)- (1,1).
fn line_map() -> Map {
    let nodes = vec![
        Node { x: 0, y: 0, item: Item::Sofa },
        Node { x: 1, y: 0, item: Item::Empty },
        Node { x: 2, y: 0, item: Item::Lamp },
        Node { x: 1, y: 1, item: Item::Chair },
    ];
    let edges = vec![
        Edge { a: 0, b: 1, wall: Wall::Fish, floor: Floor::Wood },
        Edge { a: 1, b: 2, wall: Wall::Tower, floor: Floor::Grass },
        Edge { a: 1, b: 3, wall: Wall::Butterfly, floor: Floor::Blue },
    ];
    Map::new("grid", nodes, edges).unwrap()
}

#[test]
fn camera_faces_the_world_heading_convention() {
    // Only +x (90) leads into a hallway from (0,0) on a map with one east-going grass hallway:
    // that view is mostly green floor below the centre, the other three look at a near wall.
    let map = Map::new(
        "grid",
        vec![Node { x: 0, y: 0, item: Item::Empty }, Node { x: 1, y: 0, item: Item::Empty }],
        vec![Edge { a: 0, b: 1, wall: Wall::Fish, floor: Floor::Grass }],
    )
    .unwrap();
    let green = |dir: u16| {
        let f = render_node_direction(&map, 0, 0, dir, 48);
        let m = patch_mean(&f, 48, 0.4, 0.6, 0.5, 0.7);
        m[1] - (m[0] + m[2]) / 2.0
    };
    assert!(green(90) > 40.0, "facing +x should look down the grass hallway: {}", green(90));
    for dir in [0, 180, 270] {
        assert!(green(dir) < 10.0, "facing {dir} should see a wall, not grass: {}", green(dir));
    }
    // From the far end, facing 270 (−x) looks back down the same hallway.
    let back = render_node_direction(&map, 1, 0, 270, 48);
    let m = patch_mean(&back, 48, 0.4, 0.6, 0.5, 0.7);
    assert!(m[1] - (m[0] + m[2]) / 2.0 > 40.0);
}

#[test]
fn each_floor_pattern_looks_different() {
    // Jelly (18,19) facing 90 looks down the segment to (19,19); give it each floor in turn.
    let base = jelly();
    let a = base.node_at(18, 19).unwrap();
    let b = base.node_at(19, 19).unwrap();
    let ei = base.edges.iter().position(|e| (e.a, e.b) == (a, b) || (e.a, e.b) == (b, a)).unwrap();
    let frames: Vec<(Floor, Vec<u8>)> = Floor::ALL
        .iter()
        .map(|&f| {
            let mut m = base.clone();
            m.edges[ei].floor = f;
            (f, render_node_direction(&m, 18, 19, 90, 64))
        })
        .collect();
    for i in 0..frames.len() {
        for j in i + 1..frames.len() {
            let (fi, fj) = (frames[i].0, frames[j].0);
            // The floor just ahead (bottom centre) differs in mean colour, not just in noise.
            let (pi, pj) = (patch_mean(&frames[i].1, 64, 0.35, 0.65, 0.6, 1.0), patch_mean(&frames[j].1, 64, 0.35, 0.65, 0.6, 1.0));
            assert!(l1(pi, pj) > 30.0, "{fi} and {fj} floors look alike: {pi:?} vs {pj:?}");
            // The same segment seen from one node further back (two segments away) still differs.
            assert!(changed_pixels(&frames[i].1, &frames[j].1) > 400, "{fi} vs {fj}");
        }
    }
}

#[test]
fn floor_ahead_can_be_told_from_the_frame_on_every_map() {
    // Nearest-centroid classification of the floor just ahead from the bottom-centre colour of
    // 64 × 64 node views, over all three maps (floor ahead taken from the map's edges).
    let dir = sail_dir(None);
    let mut samples: Vec<(Floor, [f32; 3])> = Vec::new();
    for name in MAP_NAMES {
        let map = load_map(&dir, name).unwrap();
        for n in &map.nodes {
            for h in Heading::ALL {
                if let Some((e, _)) = map.edge_ahead(n.x, n.y, h) {
                    let f = render_node_direction(&map, n.x, n.y, h.degrees(), 64);
                    samples.push((e.floor, patch_mean(&f, 64, 0.4, 0.6, 0.62, 0.8)));
                }
            }
        }
    }
    let mut centroid = [[0f32; 3]; 8];
    let mut count = [0f32; 8];
    for (f, m) in &samples {
        for c in 0..3 {
            centroid[f.index()][c] += m[c];
        }
        count[f.index()] += 1.0;
    }
    for k in 0..8 {
        assert!(count[k] > 0.0, "no view of floor {}", Floor::ALL[k]);
        centroid[k] = centroid[k].map(|c| c / count[k]);
    }
    let correct = samples
        .iter()
        .filter(|(f, m)| (0..8).min_by(|&a, &b| l1(*m, centroid[a]).total_cmp(&l1(*m, centroid[b]))).unwrap() == f.index())
        .count();
    let acc = correct as f32 / samples.len() as f32;
    assert!(acc > 0.95, "floor ahead recognised from colour in only {:.1} % of {} views", acc * 100.0, samples.len());
}

#[test]
fn each_item_looks_different_from_the_neighbouring_node() {
    // Jelly (14,20) facing 0 looks at (14,19), three hallway widths away; put each item there.
    let base = jelly();
    let at = base.node_at(14, 19).unwrap();
    let frames: Vec<(Item, Vec<u8>)> = Item::ALL
        .iter()
        .map(|&it| {
            let mut m = base.clone();
            m.nodes[at].item = it;
            (it, render_node_direction(&m, 14, 20, 0, 64))
        })
        .collect();
    for i in 0..frames.len() {
        for j in i + 1..frames.len() {
            let n = changed_pixels(&frames[i].1, &frames[j].1);
            assert!(n >= 12, "{:?} and {:?} look alike from the neighbouring node ({n} pixels differ)", frames[i].0, frames[j].0);
        }
    }
}

#[test]
fn item_here_is_visible_in_some_view_and_painting_ahead_shows() {
    let base = jelly();
    let at = base.node_at(17, 17).unwrap(); // barstool
    let mut empty = base.clone();
    empty.nodes[at].item = Item::Empty;
    let with = render_pose(&base, Pose::new(17, 17, Heading::North), 64);
    let without = render_pose(&empty, Pose::new(17, 17, Heading::North), 64);
    let most = (0..4).map(|k| changed_pixels(&with[k], &without[k])).max().unwrap();
    assert!(most > 64 * 64 / 10, "the item at the robot's own node hardly shows: {most} pixels");

    // Paintings on the walls of the segment ahead: each of the three differs.
    let a = base.node_at(18, 19).unwrap();
    let b = base.node_at(19, 19).unwrap();
    let ei = base.edges.iter().position(|e| (e.a, e.b) == (a, b) || (e.a, e.b) == (b, a)).unwrap();
    let frames: Vec<Vec<u8>> = Wall::ALL
        .iter()
        .map(|&w| {
            let mut m = base.clone();
            m.edges[ei].wall = w;
            render_node_direction(&m, 18, 19, 90, 64)
        })
        .collect();
    for i in 0..3 {
        for j in i + 1..3 {
            assert!(changed_pixels(&frames[i], &frames[j]) > 60, "{} vs {}", Wall::ALL[i], Wall::ALL[j]);
        }
    }
}

#[test]
fn scene_labels_on_a_hand_made_map() {
    let m = line_map();
    let s = |v: &str| Some(v.to_string());
    assert_eq!(
        scene_label(&m, 0, 0, 90),
        SceneLabel {
            floor_ahead: s("wood"),
            wall_ahead: s("fish"),
            item_here: "sofa".into(),
            item_ahead: s(""),
            floor_ahead2: s("grass"),
            item_ahead2: s("lamp"),
            continues: true,
            open_left: false,
            open_right: false,
            steps_to_wall: 2,
        }
    );
    let mid = scene_label(&m, 1, 0, 90);
    assert_eq!((mid.floor_ahead.as_deref(), mid.item_ahead.as_deref(), mid.floor_ahead2, mid.item_ahead2), (Some("grass"), Some("lamp"), None, None));
    assert!(mid.continues && !mid.open_left && mid.open_right && mid.steps_to_wall == 1);
    let down = scene_label(&m, 1, 0, 180);
    assert_eq!((down.floor_ahead.as_deref(), down.wall_ahead.as_deref(), down.item_ahead.as_deref()), (Some("blue"), Some("butterfly"), Some("chair")));
    assert!(down.open_left && down.open_right); // facing +y: left is +x (2,0), right is -x (0,0)
    let wall = scene_label(&m, 2, 0, 90);
    assert_eq!((wall.floor_ahead, wall.wall_ahead, wall.item_ahead, wall.continues, wall.steps_to_wall), (None, None, None, false, 0));
    assert_eq!(wall.item_here, "lamp");
    let json = serde_json::to_value(scene_label(&m, 0, 0, 90)).unwrap();
    let keys: Vec<&str> = json.as_object().unwrap().keys().map(String::as_str).collect();
    for k in ["floor_ahead", "wall_ahead", "item_here", "item_ahead", "floor_ahead2", "item_ahead2", "continues", "open_left", "open_right", "steps_to_wall"] {
        assert!(keys.contains(&k), "label lacks {k}");
    }
    assert_eq!(keys.len(), 10);
}

#[test]
fn render_job_writes_every_node_direction_and_labels() {
    let m = line_map();
    let (d1, d2, d3) = (tmp("job1"), tmp("job2"), tmp("job3"));
    assert_eq!(render_map_job(&m, &d1, 24, 6, 7).unwrap(), 4 * 4 + 6);
    render_map_job(&m, &d2, 24, 6, 7).unwrap();
    render_map_job(&m, &d3, 24, 6, 8).unwrap();
    let labels: serde_json::Value = serde_json::from_slice(&std::fs::read(d1.join("labels.json")).unwrap()).unwrap();
    assert_eq!(labels["map"], "grid");
    assert_eq!(labels["size"], 24);
    let views = labels["views"].as_array().unwrap();
    assert_eq!(views.len(), 22);
    assert_eq!(views[0]["file"], "0_0_0.png");
    assert_eq!(views[1]["file"], "0_0_90.png");
    assert_eq!(views[1]["x"], 0.0);
    assert_eq!(views[1]["yaw"], 90.0);
    assert_eq!(views[1]["node"], serde_json::json!([0, 0]));
    assert_eq!(views[1]["direction"], 90);
    assert_eq!(views[1]["label"]["floor_ahead"], "wood");
    assert_eq!(views[16]["file"], "aug_00000.png");
    for v in views {
        let f = v["file"].as_str().unwrap();
        let a = std::fs::read(d1.join(f)).unwrap();
        assert_eq!(a, std::fs::read(d2.join(f)).unwrap(), "{f} differs between two runs with the same seed");
        let img = image::load_from_memory(&a).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (24, 24));
        // An augmented view is near its labelled node and within 15° of its direction.
        let (x, y) = (v["x"].as_f64().unwrap(), v["y"].as_f64().unwrap());
        let node = &v["node"];
        let (nx, ny) = (node[0].as_f64().unwrap(), node[1].as_f64().unwrap());
        assert!((x - nx).abs() <= 0.5 && (y - ny).abs() <= 0.5, "{f} at ({x}, {y}) labelled ({nx}, {ny})");
        let dyaw = (v["yaw"].as_f64().unwrap() - v["direction"].as_f64().unwrap() + 540.0).rem_euclid(360.0) - 180.0;
        assert!(dyaw.abs() <= 15.0 + 1e-4, "{f} yaw off by {dyaw}");
        // Node views are exactly the node frames.
        if !f.starts_with("aug_") {
            let expect = render_node_direction(&m, nx as i32, ny as i32, v["direction"].as_u64().unwrap() as u16, 24);
            assert!(img.into_raw() == expect, "{f}");
        }
    }
    // Another seed gives other augmented views; node views are unaffected.
    let a = std::fs::read(d1.join("aug_00000.png")).unwrap();
    assert_ne!(a, std::fs::read(d3.join("aug_00000.png")).unwrap());
    assert_eq!(std::fs::read(d1.join("1_0_90.png")).unwrap(), std::fs::read(d3.join("1_0_90.png")).unwrap());
    for d in [d1, d2, d3] {
        let _ = std::fs::remove_dir_all(d);
    }
}
