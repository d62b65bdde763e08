//! Records the tract (and `ort`) versions Cargo.lock resolved, so reports name the engines they
//! timed (not a copied string).
fn locked(lock: &str, name: &str) -> Option<String> {
    lock.split("[[package]]")
        .find(|p| p.contains(&format!("name = \"{name}\"\n")))
        .and_then(|p| p.lines().find_map(|l| l.strip_prefix("version = \"")))
        .map(|v| v.trim_end_matches('"').to_string())
}

fn main() {
    let lock = std::fs::read_to_string("../Cargo.lock").expect("Cargo.lock beside the workspace");
    let tract = locked(&lock, "tract-onnx").expect("tract-onnx in Cargo.lock");
    println!("cargo:rustc-env=TRACT_VERSION={tract}");
    // Only the `ort` feature's native peer (native.rs) names it.
    println!("cargo:rustc-env=ORT_CRATE_VERSION={}", locked(&lock, "ort").unwrap_or_else(|| "?".to_string()));
    println!("cargo:rerun-if-changed=../Cargo.lock");
}
