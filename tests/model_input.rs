//! Bad input to the runtime core (models, frames, instructions): each gets a clear error naming
//! what was wrong, never a panic.

use std::path::{Path, PathBuf};

use sailnav::model::{Kind, Model};
use sailnav::navigator::Navigator;
use sailnav::observe::read_png;
use sailnav::tokenizer::TokenError;
use sailnav::pose::{Heading, Pose};

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn model_of(kind: &str) -> PathBuf {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models()).unwrap().flatten().map(|e| e.path()).collect();
    dirs.sort();
    dirs.into_iter()
        .find(|d| d.file_name().unwrap().to_string_lossy().starts_with(kind) && d.join("manifest.json").exists())
        .unwrap_or_else(|| panic!("models/ holds no {kind}* model"))
}

/// A scratch copy of a model folder.
fn copy_model(src: &Path, tag: &str) -> PathBuf {
    let dst = std::env::temp_dir().join(format!("sailnav-bad-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(src).unwrap().flatten() {
        if e.path().is_file() {
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
    dst
}

fn load_err(dir: &Path) -> String {
    match Model::load(dir, 1) {
        Ok(_) => panic!("{} loaded, but it is broken", dir.display()),
        Err(e) => format!("{e:#}"),
    }
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut m);
    std::fs::write(&p, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[test]
fn corrupted_onnx_file_is_refused_naming_the_file() {
    let dir = copy_model(&model_of("lo-"), "corrupt");
    let f = dir.join("decoder.onnx");
    let mut bytes = std::fs::read(&f).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5a;
    }
    std::fs::write(&f, &bytes).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("decoder.onnx") && e.contains("sha256"), "{e}");

    // Even with the manifest's checksum updated, tract's refusal names the file.
    std::fs::write(&f, b"this is not an ONNX protobuf").unwrap();
    let sha = sailnav::model::sha256_file(&f).unwrap();
    edit_manifest(&dir, |m| m["files"]["decoder.onnx"] = sha.into());
    let e = load_err(&dir);
    assert!(e.contains("decoder.onnx") && e.contains("ONNX"), "{e}");
}

#[test]
fn manifest_naming_a_missing_input_is_refused_naming_the_field() {
    let dir = copy_model(&model_of("lo-"), "input");
    edit_manifest(&dir, |m| {
        let inputs = m["graphs"]["decoder"]["inputs"].as_object_mut().unwrap();
        let spec = inputs.remove("prev_action").unwrap();
        inputs.insert("previous_action".into(), spec);
    });
    let e = load_err(&dir);
    assert!(e.contains("graphs.decoder.inputs") && e.contains("decoder.onnx") && e.contains("prev_action"), "{e}");

    let dir = copy_model(&model_of("lo-"), "shape");
    edit_manifest(&dir, |m| m["graphs"]["decoder"]["outputs"]["log_probs"]["shape"] = serde_json::json!(["B", 5]));
    let e = load_err(&dir);
    assert!(e.contains("graphs.decoder.outputs.log_probs"), "{e}");

    let dir = copy_model(&model_of("lo-"), "missing");
    std::fs::remove_file(dir.join("encoder.onnx")).unwrap();
    let e = load_err(&dir);
    assert!(e.contains("encoder.onnx") && e.contains("files"), "{e}");

    let e = load_err(Path::new("/nonexistent/model"));
    assert!(e.contains("manifest.json"), "{e}");
}

#[test]
fn wrong_image_size_is_refused() {
    let dir = model_of("vg-");
    let mut model = Model::load(&dir, 1).unwrap();
    assert_eq!(model.kind(), Kind::Vg);
    let img = model.image().unwrap().clone();
    let f = model.feature_width();
    let mut out = vec![0.0; 4 * f];
    let small = vec![0u8; 4 * (img.width - 1) * (img.height - 1) * 3];
    let e = format!("{:#}", model.backbone_features(&small, &mut out).unwrap_err());
    assert!(e.contains("frame set") && e.contains(&format!("{}", img.width)), "{e}");

    // A PNG of another size is refused with its path and both sizes.
    let png = std::env::temp_dir().join(format!("sailnav-bad-{}.png", std::process::id()));
    image::RgbImage::new(img.width as u32 + 3, img.height as u32).save(&png).unwrap();
    let e = format!("{:#}", read_png(&png, img.width, img.height).unwrap_err());
    assert!(e.contains(&png.display().to_string()) && e.contains(&format!("{}x{}", img.width + 3, img.height)), "{e}");

    // A manifest whose image size disagrees with the backbone graph.
    let copy = copy_model(&dir, "image");
    edit_manifest(&copy, |m| m["image"]["height"] = serde_json::json!(img.height + 8));
    let e = load_err(&copy);
    assert!(e.contains("backbone") && e.contains("image"), "{e}");
}

#[test]
fn empty_oversized_and_unknown_instructions() {
    let mut nav = Navigator::new(Model::load(&model_of("lo-"), 1).unwrap()).unwrap();
    let start = Pose::new(18, 19, Heading::East);
    let err = |nav: &mut Navigator, text: &str| nav.begin(text, start).unwrap_err().downcast::<TokenError>().unwrap();
    assert_eq!(err(&mut nav, ""), TokenError::Empty);
    assert_eq!(err(&mut nav, "  ,;  -- !"), TokenError::Empty);
    let max = nav.model.manifest.max_tokens;
    let long = vec!["go"; max + 1].join(" ");
    assert_eq!(err(&mut nav, &long), TokenError::TooLong { got: max + 1, max });
    assert!(matches!(err(&mut nav, "turn\u{0}left"), TokenError::Control(4)));
    // Exactly max tokens is fine.
    nav.begin(&vec!["go"; max].join(" "), start).unwrap();
    // Unknown words become the unknown id; the instruction still runs.
    let mut ids = vec![0i64; max];
    let n = nav.model.vocab.encode_into("zorblax the qwyjibo", &mut ids).unwrap();
    assert_eq!(n, 3);
    assert_eq!(ids[0], nav.model.vocab.unk as i64);
    assert_eq!(ids[2], nav.model.vocab.unk as i64);
    assert_ne!(ids[1], nav.model.vocab.unk as i64, "'the' is in every training vocabulary");
    assert!(ids[3..].iter().all(|&i| i == nav.model.vocab.pad as i64));
    nav.begin("zorblax the qwyjibo", start).unwrap();
    // Case and punctuation do not matter, as in Python.
    let mut a = vec![0i64; max];
    let mut b = vec![0i64; max];
    nav.model.vocab.encode_into("Turn LEFT, at the pink-flowered hall!", &mut a).unwrap();
    nav.model.vocab.encode_into("turn left at the pink flowered hall", &mut b).unwrap();
    assert_eq!(a, b);
}
