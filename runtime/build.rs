//! Records the tract version Cargo.lock resolved, so reports name the engine they timed (not a copied string).
fn main() {
    let lock = std::fs::read_to_string("../Cargo.lock").expect("Cargo.lock beside the workspace");
    let version = lock
        .split("[[package]]")
        .find(|p| p.contains("name = \"tract-onnx\"\n"))
        .and_then(|p| p.lines().find_map(|l| l.strip_prefix("version = \"")))
        .map(|v| v.trim_end_matches('"').to_string())
        .expect("tract-onnx in Cargo.lock");
    println!("cargo:rustc-env=TRACT_VERSION={version}");
    println!("cargo:rerun-if-changed=../Cargo.lock");
}
