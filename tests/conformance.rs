//! Conformance: the tract runtime against the PyTorch reference, driven by `fixtures/` (written
//! by `python -m export.fixtures` from the committed models). Per-step log-probs within 1e-4,
//! identical greedy and beam action sequences, backbone features within 1e-4.

use std::path::Path;

use sailnav::atlas::Atlas;
use sailnav::beam::World;
use sailnav::observe::Blind;
use sailnav::model::{Kind, Model};
use sailnav::navigator::Navigator;
use sailnav::observe::{read_png, Observer};
use sailnav::sail::{sail_dir, Sail, MAP_NAMES};
use serde::Deserialize;

mod common;
use common::{root, Episodes};

const TOL: f32 = 1e-4;

#[derive(Deserialize)]
struct Frame {
    file: String,
    map: String,
    x: i32,
    y: i32,
    direction: u16,
    features: Vec<f32>,
}

#[derive(Deserialize)]
struct Frames {
    size: usize,
    frames: Vec<Frame>,
}

/// Every model folder under models/ that is a fold or deployment model (not a bench export).
fn shipped_models() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(root().join("models"))
        .expect("models/ is missing")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("manifest.json").exists())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| !n.starts_with("bench-"))
        .collect();
    names.sort();
    names
}

fn load_fixture<T: for<'de> Deserialize<'de>>(path: &Path) -> T {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("fixture {} is missing ({e}); regenerate with `python -m export.fixtures`", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("fixture {} is malformed: {e}", path.display()))
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn check_model(sail: &Sail, name: &str) {
    let fixture_dir = root().join("fixtures").join(name);
    let fx: Episodes = load_fixture(&fixture_dir.join("episodes.json"));
    assert_eq!(fx.model, name, "{}: fixture is for another model", fixture_dir.display());
    let per_map: Vec<usize> = MAP_NAMES.iter().map(|m| fx.episodes.iter().filter(|e| e.map == *m).count()).collect();
    assert!(fx.episodes.len() >= 30 && per_map.iter().all(|&n| n >= 10), "{name}: fixture too small: {per_map:?}");
    let dir = root().join("models").join(name);
    let mut greedy = Navigator::new(Model::load(&dir, 1).unwrap()).unwrap();
    let mut beam = Navigator::new(Model::load(&dir, fx.beam_width).unwrap()).unwrap();
    let vg = greedy.model.kind() == Kind::Vg;

    let mut atlases: Vec<Option<Atlas>> = Vec::new();
    for map in &sail.maps {
        atlases.push(if vg { Some(Atlas::build(&mut greedy.model, map).unwrap()) } else { None });
    }
    let mut blind = Blind;
    let mut worst = 0.0f32;
    let mut plan_tokens = std::collections::BTreeSet::new();
    for ep in &fx.episodes {
        let m = MAP_NAMES.iter().position(|n| *n == ep.map).unwrap();
        let map = &sail.maps[m];
        let world = World::Known(map);
        let what = format!("{name} episode {} ({})", ep.id, ep.map);

        let mut ids = vec![0i64; greedy.model.manifest.max_tokens];
        let n = greedy.model.vocab.encode_into(&ep.text, &mut ids).unwrap();
        assert_eq!(&ids[..n], ep.tokens.as_slice(), "{what}: tokens differ from Python's");

        let obs: &mut dyn Observer = match &mut atlases[m] {
            Some(a) => a,
            None => &mut blind,
        };
        let forced = greedy.force(&ep.text, ep.start, &ep.gold, world, obs).unwrap();
        // An instruction of at most 16 tokens runs the decoders planned for 16 (model.rs, TOKEN_RUNGS).
        let tokens = greedy.stats().tokens;
        assert_eq!(tokens, if n <= 16 { 16 } else { greedy.model.manifest.max_tokens }, "{what}: {n} tokens ran the {tokens}-token decoder");
        plan_tokens.insert(tokens);
        assert!(forced.attention.iter().all(|a| a.len() == n), "{what}: attention over the instruction's {n} tokens");
        assert_eq!(forced.log_probs.len(), ep.teacher_log_probs.len(), "{what}: teacher-forced step count");
        for (s, (ours, theirs)) in forced.log_probs.iter().zip(&ep.teacher_log_probs).enumerate() {
            let d = max_diff(ours, theirs);
            worst = worst.max(d);
            assert!(d <= TOL, "{what}: step {s}: log-probs {ours:?} vs reference {theirs:?} (diff {d:e})");
        }
        for (label, nav, want) in [("greedy", &mut greedy, &ep.greedy), ("beam", &mut beam, &ep.beam)] {
            let got = nav.decode(&ep.text, ep.start, world, obs).unwrap();
            assert_eq!(got.actions, want.actions, "{what}: {label} actions differ");
            assert_eq!(got.final_pose, want.final_pose, "{what}: {label} final pose differs");
            assert!((got.score - want.score).abs() < 1e-3, "{what}: {label} score {} vs {}", got.score, want.score);
        }
        // Step by step, as on the robot: greedy one action per step gives the same sequence.
        greedy.begin(&ep.text, ep.start).unwrap();
        let mut stepped = Vec::new();
        while !greedy.stopped() {
            stepped.push(greedy.step(world, obs).unwrap());
        }
        assert_eq!(stepped, ep.greedy.actions, "{what}: step-wise greedy differs from offline greedy");
        assert_eq!(greedy.pose(), ep.greedy.final_pose, "{what}: step-wise greedy ends elsewhere");
    }
    eprintln!("{name}: {} episodes conform; worst log-prob difference {worst:e}", fx.episodes.len());
    assert_eq!(plan_tokens.len(), 2, "{name}: the fixtures exercise both token rungs: {plan_tokens:?}");

    if vg {
        let fr: Frames = load_fixture(&fixture_dir.join("frames.json"));
        assert!(fr.frames.len() >= 8, "{name}: fewer than 8 fixture frames");
        let img = greedy.model.image().unwrap().clone();
        assert_eq!(fr.size, img.width, "{name}: fixture frames are not at the model's size");
        let f = greedy.model.feature_width();
        let n = fr.size * fr.size * 3;
        for frame in &fr.frames {
            let png = read_png(&fixture_dir.join(&frame.file), fr.size, fr.size).unwrap();
            let map = sail.map(&frame.map).unwrap();
            let rendered = sailnav::render::render_node_direction(map, frame.x, frame.y, frame.direction, fr.size as u32);
            assert!(png == rendered, "{name}: {} is stale: the renderer now draws another picture", frame.file);
            // The backbone sees four views; put the frame in every slot.
            let mut set = vec![0u8; 4 * n];
            for v in 0..4 {
                set[v * n..(v + 1) * n].copy_from_slice(&png);
            }
            let mut out = vec![0.0; 4 * f];
            greedy.model.backbone_features(&set, &mut out).unwrap();
            let d = max_diff(&out[..f], &frame.features);
            assert!(d <= TOL, "{name}: {}: backbone features differ by {d:e}", frame.file);
            let a = atlases[MAP_NAMES.iter().position(|m| *m == frame.map).unwrap()].as_ref().unwrap();
            assert_eq!(a.view(frame.x, frame.y, frame.direction).unwrap(), &out[..f], "{name}: atlas disagrees with a direct backbone run");
        }
    }
}

#[test]
fn every_model_has_fixtures_and_conforms() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let models = shipped_models();
    assert!(!models.is_empty(), "models/ holds no model");
    for name in &models {
        check_model(&sail, name);
    }
}

#[test]
fn every_fixture_set_has_a_model() {
    for e in std::fs::read_dir(root().join("fixtures")).expect("fixtures/ is missing").flatten() {
        if e.path().is_dir() {
            let name = e.file_name().to_string_lossy().to_string();
            assert!(root().join("models").join(&name).join("manifest.json").exists(), "fixtures/{name} has no model in models/{name}: stale fixture set");
        }
    }
}

/// The decoder planned for 16 tokens computes what the full-length plan computes on an instruction's
/// first 16 tokens, whatever the full plan's padding states hold (they are masked): to float rounding,
/// since the two plans reduce over 16 and over the full length and tract's matmul kernels (AVX-512 on
/// some machines) may sum those in another order; masked attention stays exactly 0.
#[test]
fn the_short_decoder_plans_give_the_full_length_plans_numbers() {
    let mut seed = 0x9e37_79b9_u32;
    let mut noise = move || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        (seed as f32 / u32::MAX as f32) * 2.0 - 1.0
    };
    for name in shipped_models() {
        let mut model = Model::load(&root().join("models").join(&name), 4).unwrap();
        let max = model.manifest.max_tokens;
        let (short, full) = (model.token_rung(16), model.token_rung(max));
        assert_eq!((model.tokens_of(short), model.tokens_of(full)), (16, max), "{name}: token rungs");
        for n in [1, 9, 16] {
            for rung in 0..model.decoders[full].len() {
                let mut inputs: Vec<(&str, Vec<f32>)> = Vec::new();
                let g = &mut model.decoders[full][rung];
                for k in ["states", "mask", "v", "heading", "prev_action", "h", "c"] {
                    let Ok(ix) = g.input_index(k) else { continue }; // language only: no v, heading
                    let buf = g.input_f32(ix).unwrap();
                    let vals: Vec<f32> = match k {
                        "mask" => (0..buf.len()).map(|t| (t < n) as u8 as f32).collect(),
                        _ => (0..buf.len()).map(|_| noise()).collect(),
                    };
                    buf.copy_from_slice(&vals);
                    inputs.push((k, vals));
                }
                model.decoders[full][rung].run().unwrap();
                let g = &mut model.decoders[short][rung];
                for (k, vals) in &inputs {
                    let buf = g.input_f32(g.input_index(k).unwrap()).unwrap();
                    let len = buf.len();
                    buf.copy_from_slice(&vals[..len]); // states and mask: the first 16 tokens
                }
                g.run().unwrap();
                let (f, s) = (&model.decoders[full][rung], &model.decoders[short][rung]);
                for out in ["log_probs", "h_out", "c_out"] {
                    let (a, b) = (f.output_f32(f.output_index(out).unwrap()).unwrap(), s.output_f32(s.output_index(out).unwrap()).unwrap());
                    let worst = max_diff(a, b);
                    assert!(worst <= 1e-5, "{name}: {out} at rung {rung}, {n} tokens: the 16-token plan differs by {worst}");
                }
                let (a, b) = (f.output_f32(f.output_index("attention").unwrap()).unwrap(), s.output_f32(s.output_index("attention").unwrap()).unwrap());
                let rows = a.len() / max;
                for r in 0..rows {
                    let worst = max_diff(&a[r * max..r * max + 16], &b[r * 16..(r + 1) * 16]);
                    assert!(worst <= 1e-5, "{name}: attention row {r} at rung {rung}, {n} tokens differs by {worst}");
                    assert!(a[r * max + 16..(r + 1) * max].iter().all(|&x| x == 0.0), "{name}: masked attention is not 0");
                }
            }
        }
    }
}

/// The backbone runs as products over its pixels in patch order (morton.rs): no Im2col is left, and on random frames it
/// computes what tract's plan of the ONNX file as written computes from the same frames in NCHW.
#[test]
fn the_backbone_runs_as_products_and_computes_what_its_onnx_file_computes() {
    use tract_onnx::prelude::*;
    let mut seed = 0x2545_f491_u32;
    for name in shipped_models() {
        let dir = root().join("models").join(&name);
        let mut model = Model::load(&dir, 1).unwrap();
        if model.kind() != Kind::Vg {
            continue;
        }
        let img = model.image().unwrap().clone();
        let (h, w, f) = (img.height, img.width, model.feature_width());
        let bb = model.backbone.as_mut().unwrap();
        let ops: Vec<String> = bb.profile(1).unwrap().into_iter().map(|n| n.op).collect();
        assert!(!ops.iter().any(|op| op.contains("Im2col") || op.contains("Conv")), "{name}: the backbone still gathers patches: {ops:?}");

        let plain = tract_onnx::onnx()
            .model_for_path(dir.join("backbone.onnx"))
            .unwrap()
            .with_input_fact(0, f32::fact([4, 3, h, w]).into())
            .unwrap()
            .into_optimized()
            .unwrap()
            .into_runnable()
            .unwrap();
        let frames: Vec<u8> = (0..4 * h * w * 3)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                (seed >> 24) as u8
            })
            .collect();
        let mut nchw = vec![0f32; 4 * 3 * h * w];
        sailnav::model::preprocess(&frames, &img, None, &mut nchw);
        let want = plain.run(tvec![Tensor::from_shape(&[4, 3, h, w], &nchw).unwrap().into()]).unwrap();
        let want = want[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap();
        let mut got = vec![0f32; 4 * f];
        model.backbone_features(&frames, &mut got).unwrap();
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
        let d = max_diff(&got, want);
        assert!(scale > 0.0 && d <= 1e-5 * scale.max(1.0), "{name}: the products differ from the ONNX plan by {d:e} (features up to {scale})");
    }
}

#[test]
fn the_head_cache_serves_later_instructions_and_other_maps_without_changing_an_answer() {
    use sailnav::pose::{Heading, Pose};
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let dir = root().join("models/vg-jelly");
    let mut nav = Navigator::new(Model::load(&dir, 10).unwrap()).unwrap();
    let maps = [sail.map("jelly").unwrap(), sail.map("grid").unwrap()];
    let mut atlases: Vec<Atlas> = maps.iter().map(|m| Atlas::build(&mut nav.model, m).unwrap()).collect();
    let starts: Vec<Pose> = maps.iter().map(|m| Pose::new(m.nodes[0].x, m.nodes[0].y, Heading::North)).collect();
    let text = "go forward to the chair and turn left";
    // (the answer's actions, head rows over all its rounds) of one instruction on map i
    let mut decode = |nav: &mut Navigator, i: usize| {
        nav.begin(text, starts[i]).unwrap();
        let mut rows = 0;
        loop {
            let done = nav.round(World::Known(maps[i]), &mut atlases[i]).unwrap();
            rows += nav.stats().head_rows;
            if done {
                break;
            }
        }
        (nav.beam.answer().actions.to_vec(), rows)
    };
    let (first, rows1) = decode(&mut nav, 0);
    let (again, rows2) = decode(&mut nav, 0);
    assert!(rows1 > 0, "the first instruction runs the head");
    assert_eq!(rows2, 0, "the same instruction again finds every pose's head output cached");
    // Another map's atlas at poses the cache holds for jelly: its features differ, so the head runs
    // again, and the answers equal a fresh navigator's.
    let (other, rows3) = decode(&mut nav, 1);
    assert!(rows3 > 0, "grid's poses are not jelly's");
    let (back, _) = decode(&mut nav, 0);
    let mut fresh = Navigator::new(Model::load(&dir, 10).unwrap()).unwrap();
    assert_eq!(first, again);
    assert_eq!(back, first);
    assert_eq!(other, decode(&mut fresh, 1).0);
}
