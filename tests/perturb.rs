//! Camera changes (`perturb`), evaluation from a folder of frames (`eval --frames`) and the
//! robustness table: each change does to pixels what it says; `eval --frames` over a `render`
//! folder equals the renderer-based eval, and over a `render --perturb` folder equals
//! `eval --perturb`; bad folders are named errors.

use std::path::{Path, PathBuf};

use sailnav::eval::{eval_model, EvalOptions, EvalReport};
use sailnav::perturb::{node_frame_key, Perturb, Perturbation};
use sailnav::render::{render_map_job, render_map_job_with};
use sailnav::sail::{sail_dir, Sail};

fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models").join(name)
}

fn tmp(what: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sailnav-perturb-{what}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn apply(kind: Perturbation, seed: u64, rgb: &[u8], size: u32) -> Vec<u8> {
    let mut out = rgb.to_vec();
    Perturb::new(kind, seed).apply_node(&mut out, size, "jelly", 3, 4, 90);
    out
}

/// A 4 × 4 frame whose pixel k is grey level `levels[k % levels.len()]`.
fn grey(levels: &[u8]) -> Vec<u8> {
    (0..16).flat_map(|k| [levels[k % levels.len()]; 3]).collect()
}

#[test]
fn dark_bright_and_tint_map_pixels_as_specified() {
    let f = grey(&[0, 100, 101, 200, 255]);
    let at = |v: &[u8], k: usize| [v[3 * k], v[3 * k + 1], v[3 * k + 2]];
    // dark: × 0.6, rounded (101 → 60.6 → 61).
    let d = apply(Perturbation::Dark, 0, &f, 4);
    assert_eq!([at(&d, 0), at(&d, 1), at(&d, 2), at(&d, 3), at(&d, 4)], [[0; 3], [60; 3], [61; 3], [120; 3], [153; 3]]);
    // bright: × 1.3 + 20, clamped (200 → 280 → 255).
    let b = apply(Perturbation::Bright, 0, &f, 4);
    assert_eq!([at(&b, 0), at(&b, 1), at(&b, 2), at(&b, 3), at(&b, 4)], [[20; 3], [150; 3], [151; 3], [255; 3], [255; 3]]);
    // tint: R × 1.15, G × 1, B × 0.85 (255 × 1.15 clamps).
    let t = apply(Perturbation::Tint, 0, &f, 4);
    assert_eq!([at(&t, 1), at(&t, 3), at(&t, 4)], [[115, 100, 85], [230, 200, 170], [255, 255, 217]]);
    // Every pixel of a kind gets the same change wherever it is (these are per-pixel maps).
    for k in 0..16 {
        assert_eq!(at(&d, k), at(&d, k % 5));
    }
}

#[test]
fn blur_is_a_unit_gaussian_that_keeps_flat_frames() {
    let flat = vec![77u8; 9 * 9 * 3];
    assert_eq!(apply(Perturbation::Blur, 0, &flat, 9), flat);
    // An impulse in the red channel of the centre of a 15 × 15 frame spreads as a σ = 1 px
    // Gaussian (radius 3): compare every pixel with the 2-D kernel computed here in f64.
    let n = 15usize;
    let c = 7usize;
    let mut dot = vec![0u8; n * n * 3];
    dot[(c * n + c) * 3] = 255;
    let out = apply(Perturbation::Blur, 0, &dot, n as u32);
    let w: Vec<f64> = (0..=3).map(|i: i32| (-(i * i) as f64 / 2.0).exp()).collect();
    let sum = w[0] + 2.0 * (w[1] + w[2] + w[3]);
    let k = |d: usize| if d <= 3 { w[d] / sum } else { 0.0 };
    for y in 0..n {
        for x in 0..n {
            let want = 255.0 * k(x.abs_diff(c)) * k(y.abs_diff(c));
            let got = out[(y * n + x) * 3] as f64;
            // Rounding, and the renderer's exp approximation at exact halves (5.50 → 6).
            assert!((got - want).abs() <= 0.51, "({x}, {y}): {got}, a sigma-1 Gaussian gives {want:.2}");
            assert_eq!([out[(y * n + x) * 3 + 1], out[(y * n + x) * 3 + 2]], [0, 0], "green and blue stay dark");
        }
    }
    assert_eq!([out[(c * n + c) * 3], out[(c * n + c + 1) * 3], out[((c + 1) * n + c + 1) * 3]], [41, 25, 15]);
}

#[test]
fn noise_is_deterministic_per_seed_and_frame_and_has_sigma_12() {
    let size = 64u32;
    let mid = vec![128u8; (size * size * 3) as usize];
    let a = apply(Perturbation::Noise, 7, &mid, size);
    assert_eq!(a, apply(Perturbation::Noise, 7, &mid, size), "same seed, same frame: same bytes");
    assert_ne!(a, apply(Perturbation::Noise, 8, &mid, size), "another seed: other noise");
    let mut other = mid.clone();
    Perturb::new(Perturbation::Noise, 7).apply_node(&mut other, size, "jelly", 3, 4, 180);
    assert_ne!(a, other, "another view of the same seed: other noise");
    assert_ne!(node_frame_key("jelly", 3, 4, 90), node_frame_key("grid", 3, 4, 90));
    let n = a.len() as f64;
    let mean = a.iter().map(|&b| b as f64).sum::<f64>() / n;
    let sd = (a.iter().map(|&b| (b as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!((mean - 128.0).abs() < 0.5 && (sd - 12.0).abs() < 0.7, "mean {mean:.2}, sd {sd:.2}");
    // The other changes ignore the seed.
    for &k in Perturbation::CHANGES.iter().filter(|k| **k != Perturbation::Noise) {
        let f = grey(&[10, 90, 180]);
        assert_eq!(apply(k, 1, &f, 4), apply(k, 2, &f, 4), "{k}");
    }
}

#[test]
fn names_parse_and_all_points_to_robustness() {
    for &k in Perturbation::ALL {
        assert_eq!(Perturbation::from_arg(k.name()).unwrap(), k);
    }
    assert_eq!(Perturbation::CHANGES.iter().map(|k| k.name()).collect::<Vec<_>>(), ["dark", "bright", "tint", "blur", "noise"]);
    assert_eq!(Perturbation::ALL.len(), 6, "the five changes and random");
    let e = format!("{:#}", Perturbation::from_arg("fog").unwrap_err());
    assert!(e.contains("\"fog\"") && e.contains("dark, bright, tint, blur, noise, random"), "{e}");
    assert!(format!("{:#}", Perturbation::from_arg("all").unwrap_err()).contains("runtime robustness"));
}

fn actions(r: &EvalReport) -> Vec<(String, Vec<sailnav::world::Action>)> {
    r.episodes.iter().map(|e| (e.id.clone(), e.actions.clone())).collect()
}

fn eval(sail: &Sail, name: &str, limit: usize, frames: Option<&Path>, perturb: Option<Perturb>) -> anyhow::Result<EvalReport> {
    let mut o = EvalOptions::new(model(name));
    o.limit = Some(limit);
    o.frames = frames.map(Path::to_path_buf);
    o.perturb = perturb;
    eval_model(sail, &o)
}

#[test]
fn eval_from_a_render_folder_equals_the_renderer() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let dir = tmp("clean");
    render_map_job(sail.map("jelly").unwrap(), &dir, 64, 0, 0).unwrap();
    let a = eval(&sail, "vg-jelly", 8, None, None).unwrap();
    let b = eval(&sail, "vg-jelly", 8, Some(&dir), None).unwrap();
    assert_eq!(a.observations, "renderer");
    assert_eq!(b.observations, dir.display().to_string());
    assert_eq!(b.episodes_run, 8);
    assert_eq!(actions(&a), actions(&b), "identical actions per episode from the folder and from the renderer");
    // A folder with one subfolder per map is read through DIR/<map>.
    let root = tmp("root");
    std::fs::create_dir_all(&root).unwrap();
    std::fs::rename(&dir, root.join("jelly")).unwrap();
    let c = eval(&sail, "vg-jelly", 3, Some(&root), None).unwrap();
    assert_eq!(c.observations, root.join("jelly").display().to_string());
    assert_eq!(actions(&c), actions(&a)[..3]);
    // A language-only model ignores frames (even a folder that does not exist) and changes.
    let lo = eval(&sail, "lo-jelly", 3, None, None).unwrap();
    let lo2 = eval(&sail, "lo-jelly", 3, Some(Path::new("/nonexistent/frames")), Some(Perturb::new(Perturbation::Dark, 0))).unwrap();
    assert_eq!(lo2.observations, "none (language only)");
    assert_eq!(lo2.perturb, None);
    assert_eq!(actions(&lo), actions(&lo2));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn eval_over_a_perturbed_render_equals_eval_perturb() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let map = sail.map("jelly").unwrap();
    let clean = tmp("c");
    render_map_job(map, &clean, 64, 0, 0).unwrap();
    let base = eval(&sail, "vg-jelly", 12, None, None).unwrap();
    for &kind in Perturbation::ALL {
        let p = Perturb::new(kind, 5);
        let dir = tmp(kind.name());
        render_map_job_with(map, &dir, 64, 0, 5, Some(p)).unwrap();
        // The files are the clean render with the change applied, and differ from it.
        let (f, c) = (image::open(dir.join("14_18_90.png")).unwrap().to_rgb8().into_raw(), image::open(clean.join("14_18_90.png")).unwrap().to_rgb8().into_raw());
        let mut want = c.clone();
        p.apply_node(&mut want, 64, "jelly", 14, 18, 90);
        assert!(f == want && f != c, "{kind}: render --perturb wrote other bytes than the change of the clean frame");
        let n = if kind == Perturbation::Noise || kind == Perturbation::Dark { 6 } else { 3 };
        let a = eval(&sail, "vg-jelly", n, Some(&dir), None).unwrap();
        let b = eval(&sail, "vg-jelly", n, None, Some(p)).unwrap();
        assert_eq!(actions(&a), actions(&b), "{kind}: eval --frames over render --perturb differs from eval --perturb");
        assert_eq!(b.perturb.as_deref(), Some(p.label().as_str()));
        assert_eq!(b.reference_success, None, "export/ has no figure for perturbed frames");
        // The changed frames reach the backbone: the answers' scores move (a robust model may keep
        // every action, so actions alone cannot tell).
        let scores = |r: &EvalReport| r.episodes.iter().map(|e| e.score).collect::<Vec<_>>();
        assert_ne!(scores(&b), scores(&base)[..n], "{kind}: no episode's score changed: the frames may not reach the backbone");
        let _ = std::fs::remove_dir_all(&dir);
    }
    let _ = std::fs::remove_dir_all(&clean);
}

#[test]
fn bad_frames_folders_are_named_errors() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let map = sail.map("jelly").unwrap();
    let dir = tmp("bad");
    render_map_job(map, &dir, 64, 0, 0).unwrap();
    std::fs::remove_file(dir.join("14_18_180.png")).unwrap();
    let e = format!("{:#}", eval(&sail, "vg-jelly", 2, Some(&dir), None).unwrap_err());
    assert!(e.contains("14_18_180.png") && e.contains("cannot read frame"), "{e}");
    let small = tmp("small");
    render_map_job(map, &small, 32, 0, 0).unwrap();
    let e = format!("{:#}", eval(&sail, "vg-jelly", 2, Some(&small), None).unwrap_err());
    assert!(e.contains("14_18_0.png is 32x32, the model needs 64x64"), "{e}");
    let e = format!("{:#}", eval(&sail, "vg-jelly", 2, Some(Path::new("/nonexistent/frames")), None).unwrap_err());
    assert!(e.contains("/nonexistent/frames") && e.contains("does not exist"), "{e}");
    // --all needs one subfolder per map.
    let e = format!("{:#}", sailnav::eval::eval_all(&sail, &model(""), 10, false, Some(&small), None).unwrap_err());
    assert!(e.contains(&small.join("grid").display().to_string()), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&small);
}

#[test]
fn robustness_runs_every_vg_folder_clean_and_under_each_change() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    // A models folder with one vg model, one language-only model (not run) and an unfinished
    // vg-* folder (skipped, named).
    let models = tmp("models");
    std::fs::create_dir_all(models.join("vg-unfinished")).unwrap();
    std::os::unix::fs::symlink(model("vg-l"), models.join("vg-l")).unwrap();
    std::os::unix::fs::symlink(model("lo-l"), models.join("lo-l")).unwrap();
    let mut o = sailnav::robustness::RobustnessOptions::new(models.clone());
    o.limit = Some(4);
    let r = sailnav::robustness::robustness(&sail, &o).unwrap();
    assert_eq!(r.models.len(), 1);
    let m = &r.models[0];
    assert_eq!((m.model.as_str(), m.heldout.as_str(), m.episodes), ("vg-l", "l", 4));
    let names: Vec<&str> = m.conditions.iter().map(|c| c.change.as_str()).collect();
    assert_eq!(names, ["clean", "dark", "bright", "tint", "blur", "noise"]);
    let clean = eval(&sail, "vg-l", 4, None, None).unwrap();
    assert_eq!(m.conditions[0].success, clean.success);
    assert_eq!(m.conditions[0].sign_p, 1.0);
    for c in &m.conditions[1..] {
        assert!((c.drop - (clean.success - c.success)).abs() < 1e-9, "{}", c.change);
        assert!(c.lost + c.gained <= c.actions_changed, "{}: a success changes only with the actions", c.change);
        assert_eq!(c.sign_p, sailnav::robustness::sign_test(c.lost, c.gained), "{}", c.change);
    }
    // Two of the changes against eval --perturb directly (each run loads the model anew).
    for k in [Perturbation::Dark, Perturbation::Noise] {
        let e = eval(&sail, "vg-l", 4, None, Some(Perturb::new(k, 0))).unwrap();
        assert_eq!(m.conditions[1 + k.index()].success, e.success, "{k}");
    }
    assert!(r.skipped.iter().any(|s| s.ends_with("vg-unfinished")));
    let t = sailnav::robustness::table(&r);
    assert!(t.starts_with("test success") && t.contains("vg-l") && t.contains("noise") && t.contains("skipped") && !t.contains("lo-l"), "{t}");
    // The dev half, to choose among models without test: its clean run is eval's on dev.
    o.split = sailnav::world::Split::Dev;
    o.limit = Some(3);
    let d = sailnav::robustness::robustness(&sail, &o).unwrap();
    let mut e = EvalOptions::new(model("vg-l"));
    (e.limit, e.split) = (Some(3), sailnav::world::Split::Dev);
    let dev = eval_model(&sail, &e).unwrap();
    assert_eq!((d.split, d.models[0].episodes), (sailnav::world::Split::Dev, 3));
    assert_eq!(d.models[0].conditions[0].success, dev.success);
    assert!(dev.episodes.iter().all(|x| clean.episodes.iter().all(|y| y.id != x.id)), "dev and test share an episode");
    assert!(sailnav::robustness::table(&d).starts_with("dev success"));
    o.split = sailnav::world::Split::Train;
    let err = sailnav::robustness::robustness(&sail, &o).unwrap_err();
    assert!(format!("{err:#}").contains("--split dev or test"), "{err:#}");
    let _ = std::fs::remove_dir_all(&models);
}

/// `random` draws a whole camera per frame from (seed, frame): the same again for the same pair, another for another
/// frame or seed, and within the generated worlds' ranges (a mid-grey frame stays within brightness x contrast of
/// them, plus noise).
#[test]
fn random_draws_a_camera_per_frame_and_seed() {
    let size = 16u32;
    let mid = vec![128u8; (size * size * 3) as usize];
    let at = |seed: u64, x: i32| {
        let mut f = mid.clone();
        Perturb::new(Perturbation::Random, seed).apply_node(&mut f, size, "grid", x, 1, 0);
        f
    };
    assert_eq!(at(5, 1), at(5, 1), "same seed, same frame: same bytes");
    let mean = |f: &[u8]| f.iter().map(|&b| b as f64).sum::<f64>() / f.len() as f64;
    let means: Vec<f64> = (0..12).map(|x| mean(&at(5, x))).collect();
    let spread = means.iter().cloned().fold(f64::MIN, f64::max) - means.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 10.0, "frames of one seed share one camera: means {means:?}");
    assert_ne!(at(5, 1), at(6, 1), "another seed: another camera");
    for m in means {
        // 128 x brightness 0.6..1.4 (contrast leaves mid-grey; tint 0.85..1.15 per channel averages within it)
        assert!((0.6 * 0.85 * 128.0 - 3.0..=1.4 * 1.15 * 128.0 + 3.0).contains(&m), "mean {m} outside the ranges");
    }
}
