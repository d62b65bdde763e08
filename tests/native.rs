//! The native peer (feature `ort`): the same navigator on onnxruntime's C API gives the actions
//! tract gives, on every conformance fixture episode (`fixtures/`), greedy and with the
//! fixture's beam, and its teacher-forced log-probs are within 1e-4 of the PyTorch reference.
//! `cargo test --release --features ort --test native`; skipped, saying why, when the
//! onnxruntime library is not there.

use std::path::Path;

use sailnav::atlas::Atlas;
use sailnav::beam::World;
use sailnav::model::{Engine, Kind, Manifest, Model};
use sailnav::native::{lib_path, Ort};
use sailnav::navigator::Navigator;
use sailnav::observe::{Blind, Observer};
use sailnav::sail::{sail_dir, Sail, MAP_NAMES};

mod common;
use common::{root, Episodes};

const TOL: f32 = 1e-4;

/// A navigator for `dir` on `engine` with beam `width`, and its engine's atlas of every map.
fn navigator(dir: &Path, width: usize, engine: &Engine, sail: &Sail) -> (Navigator, Vec<Option<Atlas>>) {
    let mut nav = Navigator::new(Model::load_on(dir, Manifest::load(dir).unwrap(), width, engine).unwrap()).unwrap();
    let vg = nav.model.kind() == Kind::Vg;
    let atlases = sail.maps.iter().map(|m| vg.then(|| Atlas::build(&mut nav.model, m).unwrap())).collect();
    (nav, atlases)
}

/// The onnxruntime library, or None (said) when it is not installed.
fn library() -> Option<std::path::PathBuf> {
    // The default is relative to the project root (where the runtime runs); tests run elsewhere.
    let lib = lib_path(None);
    let lib = if lib.is_relative() { root().join(lib) } else { lib };
    if !lib.exists() {
        eprintln!(
            "SKIPPED: no onnxruntime library at {} (install the pinned wheel: .venv/bin/pip install -r export/requirements.txt, or set ORT_DYLIB_PATH)",
            lib.display()
        );
        return None;
    }
    Some(lib)
}

#[test]
fn bench_runs_both_engines_in_turns_over_the_same_episodes() {
    let Some(lib) = library() else { return };
    // A process of its own per run: onnxruntime allows one environment per process.
    for (model, mode) in [("vg-jelly", None), ("vg-jelly", Some("--backbone-only")), ("lo-grid", None)] {
        let what = format!("{model} {}", mode.unwrap_or("steps"));
        let out = std::env::temp_dir().join(format!("sailnav-native-bench-{}-{model}-{}.json", std::process::id(), mode.is_some()));
        let st = std::process::Command::new(env!("CARGO_BIN_EXE_runtime"))
            .current_dir(root())
            .args(["bench", "--ort", "--steps", "60", "--warmup", "5", "--model", &format!("models/{model}")])
            .args(["--ort-lib", lib.to_str().unwrap(), "--json", out.to_str().unwrap()])
            .args(mode)
            .output()
            .unwrap();
        assert!(st.status.success(), "{what}: bench failed: {}", String::from_utf8_lossy(&st.stderr));
        let rt: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
        let _ = std::fs::remove_file(&out);
        let ort = &rt["native"];
        let num = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{what}: no number {k} in {v}"));
        assert!(ort["engine"].as_str().unwrap().starts_with("onnxruntime"), "{what}: {}", ort["engine"]);
        assert_eq!((num(&rt, "steps"), num(ort, "steps")), (60.0, 60.0), "{what}");
        // Taking turns, each engine's measured span overlaps the other's: neither ran all its steps first.
        let span = |v: &serde_json::Value| (num(v, "measured_from_s"), num(v, "measured_to_s"));
        let (a, b) = (span(&rt), span(ort));
        assert!(a.0 < b.1 && b.0 < a.1, "{what}: the runtime measured {a:?} s, onnxruntime {b:?} s");
        if mode.is_none() {
            // The same episodes in the same order, cut at the same step, with the same actions.
            assert_eq!(rt["actions"], ort["actions"], "{what}");
            let steps: usize = rt["actions"].as_array().unwrap().iter().map(|e| e.as_array().unwrap().len()).sum();
            assert_eq!(steps, 65, "{what}: warm-up and measured steps");
            assert!(num(ort, "episodes_compared") >= 3.0, "{what}");
            assert_eq!(ort["episodes_differ"].as_array().map(Vec::len), Some(0), "{what}");
        }
    }
}

#[test]
fn onnxruntime_takes_tracts_actions_on_every_fixture() {
    let Some(lib) = library() else { return };
    let ort = Engine::Ort(Ort::load(&lib, 1).unwrap());
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let mut names: Vec<String> = std::fs::read_dir(root().join("fixtures")).unwrap().flatten().filter(|e| e.path().is_dir()).map(|e| e.file_name().to_string_lossy().to_string()).collect();
    names.sort();
    assert!(!names.is_empty(), "fixtures/ holds no fixture set");
    for name in &names {
        let fx: Episodes = serde_json::from_str(&std::fs::read_to_string(root().join("fixtures").join(name).join("episodes.json")).unwrap()).unwrap();
        let dir = root().join("models").join(name);
        let mut worst = 0.0f32;
        let mut differ = 0;
        for width in [1, fx.beam_width] {
            let (mut tract, mut tract_atlas) = navigator(&dir, width, &Engine::Tract, &sail);
            let (mut native, mut native_atlas) = navigator(&dir, width, &ort, &sail);
            for ep in &fx.episodes {
                let m = MAP_NAMES.iter().position(|n| *n == ep.map).unwrap();
                let world = World::Known(&sail.maps[m]);
                let what = format!("{name} episode {} ({}), beam {width}", ep.id, ep.map);
                let (mut blind_t, mut blind_n) = (Blind, Blind);
                // Each engine imagines other poses through its own backbone's atlas.
                let (to, no): (&mut dyn Observer, &mut dyn Observer) = match (&mut tract_atlas[m], &mut native_atlas[m]) {
                    (Some(a), Some(b)) => (a, b),
                    _ => (&mut blind_t, &mut blind_n),
                };
                if width == 1 {
                    let forced = native.force(&ep.text, ep.start, &ep.gold, world, no).unwrap();
                    for (s, (ours, theirs)) in forced.log_probs.iter().zip(&ep.teacher_log_probs).enumerate() {
                        let d = ours.iter().zip(theirs).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
                        worst = worst.max(d);
                        assert!(d <= TOL, "{what}: step {s}: onnxruntime log-probs {ours:?} vs reference {theirs:?} (diff {d:e})");
                    }
                }
                let a = tract.decode(&ep.text, ep.start, world, to).unwrap().actions;
                let b = native.decode(&ep.text, ep.start, world, no).unwrap().actions;
                let want = if width == 1 { &ep.greedy.actions } else { &ep.beam.actions };
                assert_eq!(&a, want, "{what}: tract differs from the fixture");
                if a != b {
                    differ += 1;
                    eprintln!("{what}: onnxruntime {b:?}, tract {a:?}");
                }
            }
        }
        eprintln!("{name}: {} episodes x (greedy, beam {}): {differ} differ on onnxruntime; worst log-prob difference {worst:e}", fx.episodes.len(), fx.beam_width);
        assert_eq!(differ, 0, "{name}: onnxruntime's actions differ from tract's");
    }
}
