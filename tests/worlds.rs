//! `runtime worlds`: generated maps obey SAIL's world rules, the job is deterministic, its
//! labels.json has `runtime render`'s schema, and the per-view item labels agree with what the
//! frames show.

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};

use sailnav::pose::Heading;
use sailnav::render::{render_map_job, scene_label, supersampling, view_label, Scene, ITEM_VISIBLE_MIN};
use sailnav::sail::{Edge, Floor, Item, Map, Node, Wall};
use sailnav::worlds::{self, generate, render_generated, view_poses, views_seed, world_seed, worlds_job, WorldsOptions};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sailnav-worlds-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn opts(seed: u64, count: usize, views: usize, size: u32, out: &Path) -> WorldsOptions {
    WorldsOptions { seed, count, views, size, out: out.to_path_buf() }
}

/// Every file of a folder (name → bytes).
fn files(d: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(d).unwrap().map(|e| e.unwrap()).map(|e| (e.file_name().into_string().unwrap(), std::fs::read(e.path()).unwrap())).collect()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

fn is_connected(m: &Map) -> bool {
    let mut adj = vec![Vec::new(); m.nodes.len()];
    for e in &m.edges {
        adj[e.a].push(e.b);
        adj[e.b].push(e.a);
    }
    let mut seen = vec![false; m.nodes.len()];
    let mut q = VecDeque::from([0]);
    seen[0] = true;
    while let Some(i) = q.pop_front() {
        for &j in &adj[i] {
            if !seen[j] {
                seen[j] = true;
                q.push_back(j);
            }
        }
    }
    seen.iter().all(|&s| s)
}

/// Lengths (in edges) of the maximal straight hallway runs, and how many adjacent pairs of
/// edges within runs share their floor, of how many.
fn runs(m: &Map) -> (Vec<usize>, usize, usize) {
    let mut lengths = Vec::new();
    let (mut same, mut pairs) = (0, 0);
    for n in &m.nodes {
        for h in [Heading::East, Heading::South] {
            // A run starts where no edge arrives from behind.
            if m.edge_ahead(n.x, n.y, h.back()).is_some() {
                continue;
            }
            let (mut x, mut y, mut len, mut prev): (i32, i32, usize, Option<Floor>) = (n.x, n.y, 0, None);
            while let Some((e, b)) = m.edge_ahead(x, y, h) {
                if let Some(p) = prev {
                    pairs += 1;
                    same += (p == e.floor) as usize;
                }
                prev = Some(e.floor);
                len += 1;
                (x, y) = (m.nodes[b].x, m.nodes[b].y);
            }
            if len > 0 {
                lengths.push(len);
            }
        }
    }
    (lengths, same, pairs)
}

#[test]
fn generated_maps_obey_the_world_rules() {
    let (mut items, mut floors, mut walls) = (HashSet::new(), HashSet::new(), HashSet::new());
    let (mut with_item, mut total_nodes, mut same, mut pairs, mut long_worlds, mut loop_worlds) = (0, 0, 0, 0, 0, 0);
    let mut shapes = HashSet::new();
    let n_worlds = 200;
    for s in 0..n_worlds {
        let m = generate(s);
        assert_eq!(m.name, worlds::NAME);
        let (n, e) = (m.nodes.len(), m.edges.len());
        assert!((worlds::MIN_NODES..=worlds::MAX_NODES).contains(&n), "seed {s}: {n} nodes");
        assert!(e + 1 >= n && e <= n - 1 + (n as f64 * worlds::MAX_LOOP_SHARE) as usize, "seed {s}: {e} edges for {n} nodes");
        let (x0, y0, x1, y1) = m.bounds();
        assert!(x1 - x0 < worlds::MAX_SIDE as i32 && y1 - y0 < worlds::MAX_SIDE as i32, "seed {s}: {}×{} grid", x1 - x0 + 1, y1 - y0 + 1);
        // Map::new accepts the parts again (distinct nodes, edges between grid neighbours, once).
        let again = Map::new("generated", m.nodes.clone(), m.edges.clone());
        assert!(again.is_ok(), "seed {s}: {:?}", again.err());
        for ed in &m.edges {
            let (a, b) = (&m.nodes[ed.a], &m.nodes[ed.b]);
            assert_eq!((a.x - b.x).abs() + (a.y - b.y).abs(), 1, "seed {s}: edge ({},{})-({},{})", a.x, a.y, b.x, b.y);
            floors.insert(ed.floor);
            walls.insert(ed.wall);
        }
        assert!(is_connected(&m), "seed {s}: not connected");
        // Same seed, same world.
        let m2 = generate(s);
        assert_eq!(serde_json::to_string(&(&m.nodes, &m.edges)).unwrap(), serde_json::to_string(&(&m2.nodes, &m2.edges)).unwrap());
        shapes.insert(serde_json::to_string(&(&m.nodes, &m.edges)).unwrap());
        for nd in &m.nodes {
            items.insert(nd.item);
            with_item += (nd.item != Item::Empty) as usize;
        }
        total_nodes += n;
        let (lengths, s_, p_) = runs(&m);
        same += s_;
        pairs += p_;
        long_worlds += (lengths.iter().any(|&l| l >= 4)) as usize;
        loop_worlds += (e >= n) as usize;
        if s + 1 == 50 {
            assert_eq!(items.len(), Item::ALL.len(), "items seen in 50 worlds: {items:?}");
            assert_eq!(floors.len(), Floor::ALL.len(), "floors seen in 50 worlds: {floors:?}");
            assert_eq!(walls.len(), Wall::ALL.len(), "paintings seen in 50 worlds: {walls:?}");
        }
    }
    assert_eq!(shapes.len(), n_worlds as usize, "different seeds gave the same world");
    let share = with_item as f64 / total_nodes as f64;
    assert!((0.25..0.55).contains(&share), "items at {:.0} % of nodes", share * 100.0);
    // Mostly one floor per straight run, with some per-edge changes.
    let keep = same as f64 / pairs as f64;
    assert!((0.7..0.97).contains(&keep), "consecutive edges of a run share their floor {:.0} % of the time", keep * 100.0);
    assert!(long_worlds * 10 >= n_worlds as usize * 8, "only {long_worlds} of {n_worlds} worlds have a straight hallway of 4+ segments");
    assert!(loop_worlds * 10 >= n_worlds as usize * 7, "only {loop_worlds} of {n_worlds} worlds have a loop");
}

#[test]
fn world_seeds_differ_per_world_and_run() {
    let a: HashSet<u64> = (0..100).map(|k| world_seed(1, k)).chain((0..100).map(|k| world_seed(2, k))).collect();
    assert_eq!(a.len(), 200);
    assert_eq!(world_seed(1, 3), world_seed(1, 3));
}

#[test]
fn job_is_deterministic_and_seeded() {
    let (d1, d2, d3) = (tmp("det1"), tmp("det2"), tmp("det3"));
    let r = worlds_job(&opts(5, 3, 8, 32, &d1)).unwrap();
    assert_eq!((r.worlds, r.frames), (3, 24));
    // The same seed on one thread gives the same bytes as on the default pool.
    rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| worlds_job(&opts(5, 3, 8, 32, &d2)).unwrap());
    worlds_job(&opts(6, 3, 8, 32, &d3)).unwrap();
    let (f1, f2, f3) = (files(&d1), files(&d2), files(&d3));
    assert_eq!(f1.len(), 24 + 2);
    assert!(f1.contains_key("w0002_v0007.png") && f1.contains_key("labels.json") && f1.contains_key("worlds.json"));
    assert_eq!(f1.keys().collect::<Vec<_>>(), f2.keys().collect::<Vec<_>>());
    for (name, bytes) in &f1 {
        assert!(bytes == &f2[name], "{name} differs between two runs with the same seed");
    }
    assert_eq!(f1.keys().collect::<Vec<_>>(), f3.keys().collect::<Vec<_>>());
    for name in ["worlds.json", "labels.json", "w0000_v0000.png", "w0002_v0007.png"] {
        assert!(f1[name] != f3[name], "{name} is the same for seeds 5 and 6");
    }
    for d in [d1, d2, d3] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn files_have_render_schema_and_reproduce_from_the_library() {
    let (seed, count, views, size) = (21u64, 3usize, 12usize, 40u32);
    let d = tmp("schema");
    worlds_job(&opts(seed, count, views, size, &d)).unwrap();
    let labels = json(&d.join("labels.json"));
    let wf = json(&d.join("worlds.json"));
    assert_eq!(labels["map"], "generated");
    assert_eq!(labels["size"], size);
    assert_eq!(labels.as_object().unwrap().len(), 3);
    let vs = labels["views"].as_array().unwrap();
    assert_eq!(vs.len(), count * views);

    // The same keys as `runtime render` writes, plus `world`.
    let rd = tmp("schema-render");
    let tiny = Map::new(
        "grid",
        vec![Node { x: 0, y: 0, item: Item::Sofa }, Node { x: 1, y: 0, item: Item::Empty }],
        vec![Edge { a: 0, b: 1, wall: Wall::Fish, floor: Floor::Grass }],
    )
    .unwrap();
    render_map_job(&tiny, &rd, 16, 0, 0).unwrap();
    let rl = json(&rd.join("labels.json"));
    let keys = |v: &serde_json::Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    let rv = &rl["views"][0];
    let mut want = keys(rv);
    want.push("world".into());
    assert_eq!(keys(&rl), keys(&labels));
    assert_eq!(keys(&rl["views"][0]["label"]), keys(&vs[0]["label"]));
    assert_eq!(keys(&rv["label"]).len(), 12, "{:?}", keys(&rv["label"]));
    assert!(keys(&rv["label"]).contains(&"item_visible".to_string()) && keys(&rv["label"]).contains(&"item_pixels".to_string()));
    // From (0,0) facing 90 the sofa stands against the west wall behind the camera; facing 270
    // the camera looks at it.
    let by_file = |f: &str| rl["views"].as_array().unwrap().iter().find(|v| v["file"] == f).unwrap().clone();
    assert_eq!(by_file("0_0_270.png")["label"]["item_visible"], "sofa");
    assert_eq!(by_file("0_0_90.png")["label"]["item_here"], "sofa");
    assert_eq!(by_file("1_0_90.png")["label"]["item_visible"], "");

    let worlds_list = wf["worlds"].as_array().unwrap();
    assert_eq!(worlds_list.len(), count);
    assert_eq!(wf["seed"], seed);
    let mut maps = Vec::new();
    for (k, w) in worlds_list.iter().enumerate() {
        assert_eq!(w["world"], k);
        let ws = w["seed"].as_u64().unwrap();
        assert_eq!(ws, world_seed(seed, k));
        let m = generate(ws);
        // The world.json format of `runtime dataset`: nodes x, y, item; edges a, b, wall, floor.
        assert_eq!(w["name"], "generated");
        assert_eq!(w["nodes"], serde_json::to_value(&m.nodes).unwrap());
        assert_eq!(w["edges"], serde_json::to_value(&m.edges).unwrap());
        assert_eq!(keys(&w["edges"][0]), ["a", "b", "wall", "floor"]);
        maps.push(m);
    }
    for (i, v) in vs.iter().enumerate() {
        let (k, j) = (i / views, i % views);
        assert_eq!(keys(v), want);
        assert_eq!(v["world"], k);
        assert_eq!(v["file"], format!("w{k:04}_v{j:04}.png"));
        let m = &maps[k];
        let g = &view_poses(m, views, views_seed(world_seed(seed, k)))[j];
        assert_eq!((v["x"].as_f64().unwrap() as f32, v["y"].as_f64().unwrap() as f32, v["yaw"].as_f64().unwrap() as f32), (g.x, g.y, g.yaw));
        let (nx, ny) = (v["node"][0].as_i64().unwrap() as i32, v["node"][1].as_i64().unwrap() as i32);
        assert!(m.node_at(nx, ny).is_some());
        let dir = v["direction"].as_u64().unwrap() as u16;
        // Near its node and within 10° of its direction.
        assert!((g.x - nx as f32).abs() <= 0.5 && (g.y - ny as f32).abs() <= 0.5);
        let dyaw = (g.yaw as f64 - dir as f64 + 540.0).rem_euclid(360.0) - 180.0;
        assert!(dyaw.abs() <= worlds::JITTER_YAW + 1e-4, "yaw off by {dyaw}");
        // The scene label of the node and direction, and the frame as the library renders it.
        let scene = Scene::new(m);
        let (rgb, cover) = render_generated(&scene, g, size);
        // (item_pixels is an f32 written as text: compare it as f32.)
        let lab = view_label(m, nx, ny, dir, &cover);
        assert_eq!(v["label"]["item_pixels"].as_f64().unwrap() as f32, lab.item_pixels);
        let mut expect = serde_json::to_value(&lab).unwrap();
        let mut got = v["label"].clone();
        expect.as_object_mut().unwrap().remove("item_pixels");
        got.as_object_mut().unwrap().remove("item_pixels");
        assert_eq!(got, expect);
        let sl = serde_json::to_value(scene_label(m, nx, ny, dir)).unwrap();
        for (key, val) in sl.as_object().unwrap() {
            assert_eq!(&v["label"][key], val, "{key}");
        }
        let img = image::open(d.join(v["file"].as_str().unwrap())).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (size, size));
        assert!(img.into_raw() == rgb, "{}", v["file"]);
        // Photometry changed the clean frame.
        assert!(rgb != scene.render(g.x, g.y, g.yaw, size));
    }
    let _ = std::fs::remove_dir_all(d);
    let _ = std::fs::remove_dir_all(rd);
}

#[test]
fn item_labels_agree_with_what_the_frames_show() {
    let (seed, count, views, size) = (11u64, 4usize, 30usize, 48u32);
    let d = tmp("items");
    worlds_job(&opts(seed, count, views, size, &d)).unwrap();
    let labels = json(&d.join("labels.json"));
    let (mut seen, mut unseen) = (0, 0);
    for (i, v) in labels["views"].as_array().unwrap().iter().enumerate() {
        let k = i / views;
        let m = generate(world_seed(seed, k));
        let g = &view_poses(&m, views, views_seed(world_seed(seed, k)))[i % views];
        let scene = Scene::new(&m);
        let (clean, cover) = scene.render_with_items(g.x, g.y, g.yaw, size);
        assert!(clean == scene.render(g.x, g.y, g.yaw, size), "render_with_items changed the bytes");
        let vis = v["label"]["item_visible"].as_str().unwrap();
        let px = v["label"]["item_pixels"].as_f64().unwrap() as f32;
        assert_eq!(vis.is_empty(), px < ITEM_VISIBLE_MIN, "{vis:?} at {px}");
        if !vis.is_empty() {
            seen += 1;
            let it = Item::parse(vis).unwrap();
            assert!(m.nodes.iter().any(|n| n.item == it), "{vis} is not in world {k}");
            assert!(cover.samples[it.index()] > 0 && (cover.share(it) - px).abs() < 1e-6);
            assert!(Item::ALL[1..].iter().all(|&o| cover.share(o) <= px), "{vis} is not the largest");
        } else {
            unseen += 1;
        }
        // Against the pictures: removing a kind changes exactly the frames its rays hit, and
        // there the pixels the mask gives it.
        for &it in &Item::ALL[1..] {
            if !m.nodes.iter().any(|n| n.item == it) {
                assert_eq!(cover.samples[it.index()], 0);
                continue;
            }
            let mut without = m.clone();
            for n in &mut without.nodes {
                if n.item == it {
                    n.item = Item::Empty;
                }
            }
            let other = Scene::new(&without).render(g.x, g.y, g.yaw, size);
            if cover.samples[it.index()] == 0 {
                assert!(other == clean, "no ray hits {it} but removing it changes view {i}");
                continue;
            }
            let mine: Vec<usize> = (0..(size * size) as usize).filter(|&p| cover.mask[p] == it.index() as u8).collect();
            let changed = mine.iter().filter(|&&p| (0..3).any(|c| clean[p * 3 + c] != other[p * 3 + c])).count();
            assert!(changed * 10 >= mine.len() * 9, "view {i}: removing {it} changes {changed} of its {} pixels", mine.len());
            // The mask holds the item's pixels: about the share of samples the counts give.
            let share_px = mine.len() as f32 / (size * size) as f32;
            assert!((share_px - cover.share(it)).abs() < 0.02 + 0.5 * cover.share(it), "{it}: mask {share_px}, samples {}", cover.share(it));
        }
    }
    assert!(seen >= 10 && unseen >= 10, "{seen} views see an item, {unseen} do not");
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn a_view_facing_a_dead_end_sees_its_item_against_the_far_wall() {
    // Node B, one segment ahead of A, with no other hallway: its item stands against B's far
    // wall, facing A. From A's centre facing B it is in the frame.
    let (mut cases, mut big, mut visible) = (0, 0, 0);
    for s in 0..60 {
        let m = generate(s);
        let scene = Scene::new(&m);
        for a in &m.nodes {
            for h in Heading::ALL {
                let Some((_, b)) = m.edge_ahead(a.x, a.y, h) else { continue };
                let nb = &m.nodes[b];
                let dead_end = Heading::ALL.iter().filter(|&&d| m.edge_ahead(nb.x, nb.y, d).is_some()).count() == 1;
                if nb.item == Item::Empty || !dead_end {
                    continue;
                }
                let (_, cover) = scene.render_with_items(a.x as f32, a.y as f32, h.degrees() as f32, 48);
                // One segment away, the primary rays hit every kind (shares measured at 64 × 64:
                // barstool 0.44 %, chair 0.7–1.3 %, hatrack 0.95 %, lamp 1.05 %, sofa 1.5 %, easel
                // 1.6–2.6 %).
                let share = cover.share(nb.item);
                assert!(share > 0.003, "world {s}: from ({},{}) facing {h}, {} at ({},{}) covers {share}", a.x, a.y, nb.item, nb.x, nb.y);
                // Its pixels are in the middle third of the frame, across.
                let cols: Vec<u32> = (0..48 * 48u32).filter(|&p| cover.mask[p as usize] == nb.item.index() as u8).map(|p| p % 48).collect();
                if !cols.is_empty() && a.item != nb.item {
                    let mean = cols.iter().sum::<u32>() as f32 / cols.len() as f32;
                    assert!((16.0..32.0).contains(&mean), "world {s}: {} seen off centre (column {mean})", nb.item);
                }
                cases += 1;
                let label = view_label(&m, a.x, a.y, h.degrees(), &cover);
                // The sofa and the easel cover more than ITEM_VISIBLE_MIN from there: the label names
                // them unless the item of A itself covers more of the frame.
                if matches!(nb.item, Item::Sofa | Item::Easel) {
                    big += 1;
                    visible += (label.item_visible == nb.item.name() || cover.share(a.item) > share) as usize;
                }
                // Turned away, the same item is not in the frame.
                let (dx, dy) = h.delta();
                assert_eq!((nb.x - a.x, nb.y - a.y), (dx, dy));
                let (_, back) = scene.render_with_items(a.x as f32, a.y as f32, h.back().degrees() as f32, 48);
                let other_has = m.nodes.iter().filter(|n| n.item == nb.item).count() > 1 || a.item == nb.item;
                if !other_has {
                    assert_eq!(back.samples[nb.item.index()], 0, "world {s}: {} seen facing away", nb.item);
                }
            }
        }
    }
    assert!(cases >= 30, "only {cases} dead-end views");
    assert!(big >= 10 && visible == big, "item_visible names the dead end's sofa or easel in only {visible} of {big} views");
}

#[test]
fn worlds_without_items_never_report_one() {
    let mut with_items_seen = 0;
    for s in 0..6u64 {
        let m = generate(s);
        let mut bare = m.clone();
        for n in &mut bare.nodes {
            n.item = Item::Empty;
        }
        let (scene, bare_scene) = (Scene::new(&m), Scene::new(&bare));
        for g in view_poses(&m, 25, s) {
            let (_, cover) = render_generated(&bare_scene, &g, 32);
            assert_eq!(cover.total, 32 * 32 * supersampling(32).pow(2));
            assert_eq!(cover.samples[0], cover.total, "a ray hit an item in an empty world");
            assert!(cover.mask.iter().all(|&k| k == 0));
            let l = view_label(&bare, g.node.0, g.node.1, g.direction, &cover);
            assert_eq!((l.item_visible.as_str(), l.item_pixels, l.scene.item_here.as_str()), ("", 0.0, ""));
            // The same poses in the world with its items do see some.
            let (_, c) = render_generated(&scene, &g, 32);
            with_items_seen += (c.visible() != Item::Empty) as usize;
        }
    }
    assert!(with_items_seen >= 10, "{with_items_seen}");
}

#[test]
fn bad_arguments_are_named_errors() {
    let d = tmp("bad");
    let err = |o: WorldsOptions| format!("{:#}", worlds_job(&o).unwrap_err());
    assert!(err(opts(1, 0, 4, 32, &d)).contains("--count"));
    assert!(err(opts(1, 2, 0, 32, &d)).contains("--views"));
    assert!(err(opts(1, 2, 4, 4, &d)).contains("--size"));
    assert!(err(opts(1, 2, 4, 5000, &d)).contains("--size"));
    assert!(!d.exists(), "bad arguments wrote {}", d.display());
    // An output folder that cannot be made: a path under a regular file.
    std::fs::create_dir_all(&d).unwrap();
    let file = d.join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let e = err(opts(1, 1, 1, 16, &file.join("out")));
    assert!(e.contains("cannot create") && e.contains("a-file"), "{e}");
    let _ = std::fs::remove_dir_all(d);
}
