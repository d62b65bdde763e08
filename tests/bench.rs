//! `runtime bench --latency --json`: every field of the schema is there and the numbers are sane
//! (positive where they must be, p50 <= p90 <= p99 <= max); not how fast they are.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

const STAGES: [&str; 7] = ["frame_receive", "preprocess", "backbone", "head", "decoder", "decoder_beam", "total"];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn first_vg_model() -> PathBuf {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root().join("models"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("manifest.json").exists() && p.file_name().unwrap().to_string_lossy().starts_with("vg-"))
        .collect();
    dirs.sort();
    dirs.into_iter().next().expect("models/ holds no vg model")
}

fn bench(args: &[&str]) -> Value {
    bench_model(&first_vg_model(), args)
}

fn bench_model(model: &Path, args: &[&str]) -> Value {
    let out = std::env::temp_dir().join(format!("sailnav-bench-{}-{}-{}.json", std::process::id(), args.len(), model.file_name().unwrap().to_string_lossy()));
    let st = Command::new(env!("CARGO_BIN_EXE_runtime"))
        .current_dir(root())
        .args(["bench", "--model", model.to_str().unwrap(), "--steps", "30", "--warmup", "3", "--json", out.to_str().unwrap()])
        .args(args)
        .output()
        .unwrap();
    assert!(st.status.success(), "bench failed: {}", String::from_utf8_lossy(&st.stderr));
    let v: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let _ = std::fs::remove_file(out);
    v
}

fn num(v: &Value, path: &str) -> f64 {
    let mut x = v;
    for k in path.split('.') {
        x = x.get(k).unwrap_or_else(|| panic!("field {path} missing"));
    }
    x.as_f64().unwrap_or_else(|| panic!("field {path} is not a number: {x}"))
}

fn check_common(v: &Value, positive_stages: &[&str]) {
    assert_eq!(v["schema"], "sailnav-bench/1");
    for k in ["engine", "model", "model_dir", "backbone", "backbone_weights", "mode", "observation", "heldout", "split"] {
        assert!(v[k].is_string(), "field {k} missing or not a string");
    }
    assert_eq!(v["steps"], 30);
    assert_eq!(v["warmup_steps"], 3);
    assert!(num(v, "threads") >= 1.0);
    assert!(v["image"].as_array().is_some_and(|a| a.len() == 2));
    for s in STAGES {
        let p = |q: &str| num(v, &format!("stages.{s}.{q}"));
        let (p50, p90, p99, max, mean) = (p("p50_ms"), p("p90_ms"), p("p99_ms"), p("max_ms"), p("mean_ms"));
        assert!(p50 >= 0.0 && p50 <= p90 && p90 <= p99 && p99 <= max, "{s}: p50 {p50} p90 {p90} p99 {p99} max {max}");
        assert!(mean >= 0.0 && mean <= max, "{s}: mean {mean}");
        if positive_stages.contains(&s) {
            assert!(p50 > 0.0, "{s}: p50 is {p50}");
        }
    }
    // every step's total includes its backbone time, so every quantile of the total is at least the backbone's
    for q in ["p50_ms", "p99_ms", "max_ms"] {
        let (total, backbone) = (num(v, &format!("stages.total.{q}")), num(v, &format!("stages.backbone.{q}")));
        assert!(total >= backbone, "total {q} {total} < backbone {q} {backbone}");
    }
    assert!(num(v, "steps_per_s") > 0.0);
    assert!(num(v, "peak_rss_mib") > 1.0);
    assert!(num(v, "machine.cores") >= 1.0);
    assert!(v["machine"]["cpu"].is_string());
    for k in ["per_step_mean", "bytes_per_step_mean", "tract_per_step_mean"] {
        assert!(num(v, &format!("allocations.{k}")) >= 0.0);
    }
    assert_eq!(v["allocations"]["counted"], true, "the binary installs a counting allocator");
    assert!(num(v, "allocations.per_step_min") <= num(v, "allocations.per_step_max"));
}

#[test]
fn bench_latency_json_has_every_field_and_sane_numbers() {
    let v = bench(&["--latency"]);
    // not the head: its cache serves most steps, so its median step can be 0 (its rows are checked below)
    check_common(&v, &["frame_receive", "decoder", "decoder_beam", "total"]);
    assert_eq!(v["mode"], "step");
    assert!(num(&v, "beam") >= 1.0);
    assert!(num(&v, "episodes") >= 1.0);
    assert!(num(&v, "rounds_per_step") >= 1.0);
    // every round scores at least one hypothesis; the head runs only on poses whose features it has not
    // seen there before (the beam revisits imagined poses, and instructions on one map revisit them again),
    // so on fewer rows than the decoder, and at least once
    let (head, dec) = (num(&v, "head_rows_per_step"), num(&v, "decoder_rows_per_step"));
    assert!(dec >= num(&v, "rounds_per_step"), "decoder rows {dec} per step");
    assert!(head > 0.0 && head < dec, "head rows {head} per step against decoder rows {dec}");
    assert!(num(&v, "backbone_runs_per_step") + num(&v, "backbone_reused_per_step") >= 1.0, "the live frames are observed every step");
    assert!(v["view_reuse"].is_boolean());
    assert_eq!(num(&v, "allocations.own_per_step_max"), 0.0, "the runtime's own code allocated in the step loop");
    let acts = v["actions"].as_array().unwrap();
    assert_eq!(acts.iter().map(|a| a.as_array().unwrap().len()).sum::<usize>(), 33, "warm-up + measured steps");
}

#[test]
fn bench_latency_runs_a_language_only_model() {
    // No frames: the beam over the known map, decoder only.
    let v = bench_model(&root().join("models/lo-jelly"), &["--latency"]);
    check_common(&v, &["decoder", "decoder_beam", "total"]);
    assert_eq!(num(&v, "backbone_runs_per_step"), 0.0);
    assert_eq!(num(&v, "head_rows_per_step"), 0.0);
    assert!(num(&v, "decoder_rows_per_step") >= num(&v, "rounds_per_step"));
    assert_eq!(num(&v, "allocations.own_per_step_max"), 0.0, "the runtime's own code allocated in the step loop");
}

#[test]
fn bench_backbone_only_json() {
    let v = bench(&["--backbone-only", "--threads", "1"]);
    check_common(&v, &["preprocess", "backbone", "total"]);
    assert_eq!(v["mode"], "backbone-only");
    assert_eq!(num(&v, "backbone_runs_per_step"), 1.0);
    assert_eq!(num(&v, "threads"), 1.0);
}

#[test]
fn ipc_bench_reports_sane_latencies_through_separate_processes() {
    // --steps 30 runs about 7 test episodes through `sim` and `daemon`.
    let v = bench(&["--latency", "--ipc"]);
    assert_eq!(v["schema"], "sailnav-bench-ipc/1");
    assert!(num(&v, "episodes_run") >= 1.0 && num(&v, "steps") >= num(&v, "episodes_run"));
    for (p50, p99) in [("step_p50_ms", "step_p99_ms"), ("handoff_p50_us", "handoff_p99_us")] {
        let (a, b) = (num(&v, p50), num(&v, p99));
        assert!(a > 0.0 && a <= b, "{p50} {a} vs {p99} {b}");
    }
    let s = num(&v, "success");
    assert!((0.0..=100.0).contains(&s));
}

#[test]
fn handoff_bench_splits_the_handoff_into_publish_notify_wake_up_and_take() {
    // The receiver busy-waits after each frame set (the daemon's default) or sleeps at once (--spin-us 0).
    for spin in ["5000", "0"] {
        let v = handoff_bench(spin);
        assert_eq!(num(&v, "spin_us").to_string(), spin);
        check_handoff(&v);
    }
}

fn handoff_bench(spin: &str) -> Value {
    let out = std::env::temp_dir().join(format!("sailnav-bench-ipc-{}-{spin}.json", std::process::id()));
    let st = Command::new(env!("CARGO_BIN_EXE_runtime"))
        .current_dir(root())
        .args(["bench-ipc", "--frames", "200", "--spin-us", spin, "--json", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(st.status.success(), "bench-ipc --spin-us {spin} failed: {}", String::from_utf8_lossy(&st.stderr));
    let v: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let _ = std::fs::remove_file(out);
    v
}

fn check_handoff(v: &Value) {
    assert_eq!(num(v, "frames"), 200.0);
    assert_eq!(num(v, "bytes"), 4.0 * 64.0 * 64.0 * 3.0);
    for part in ["handoff", "publish", "notify", "wake", "take"] {
        let (p50, p99, max) = (num(v, &format!("{part}.p50_us")), num(v, &format!("{part}.p99_us")), num(v, &format!("{part}.max_us")));
        assert!(p50 <= p99 && p99 <= max, "{part}: p50 {p50} p99 {p99} max {max}");
    }
    // Writing 48 KiB takes time, and so does a notification: neither can be 0 (a busy receiver
    // can see the sample before the notification is out, so the wake-up can be).
    for part in ["publish", "notify"] {
        assert!(num(v, &format!("{part}.p50_us")) > 0.0, "{part}");
    }
    // Each frame set's parts add up to its handoff, so no part's median exceeds the handoff's maximum.
    for part in ["publish", "notify", "wake", "take"] {
        assert!(num(v, &format!("{part}.p50_us")) <= num(v, "handoff.max_us"), "{part}");
    }
}

fn profile(model: &str, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_runtime")).current_dir(root()).args(["profile", "--model", model, "--runs", "20"]).args(args).output().unwrap()
}

/// `runtime profile --json` of every graph of `model` with `rows` rows.
fn profile_json(model: &str, rows: usize) -> Value {
    // Tests run as threads of one process: each call its own file.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let out = std::env::temp_dir().join(format!("sailnav-profile-{}-{call}-{rows}.json", std::process::id()));
    let st = profile(model, &["--rows", &rows.to_string(), "--json", out.to_str().unwrap()]);
    assert!(st.status.success(), "profile failed: {}", String::from_utf8_lossy(&st.stderr));
    let v = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let _ = std::fs::remove_file(out);
    v
}

#[test]
fn profile_times_every_node_of_each_graph_and_the_head_has_no_softmax_op() {
    let v = profile_json("models/vg-jelly", 4);
    let graphs = v["graphs"].as_array().unwrap();
    let names: Vec<&str> = graphs.iter().map(|g| g["graph"].as_str().unwrap()).collect();
    assert_eq!(names, ["encoder", "backbone", "head", "decoder"]);
    for g in graphs {
        let nodes = g["nodes"].as_array().unwrap();
        assert!(!nodes.is_empty(), "{}", g["graph"]);
        let mut ids: Vec<u64> = nodes.iter().map(|n| n["id"].as_u64().unwrap()).collect();
        ids.dedup();
        assert_eq!(ids.len(), nodes.len(), "a node is listed twice in {}", g["graph"]);
        assert!(nodes.iter().all(|n| n["seconds"].as_f64().unwrap() >= 0.0));
        let sum: f64 = nodes.iter().map(|n| n["seconds"].as_f64().unwrap()).sum();
        assert!((sum - g["seconds"].as_f64().unwrap()).abs() < 1e-9 && sum > 0.0);
        assert!(nodes.iter().any(|n| n["op"].as_str().unwrap().contains("MatMul")), "{}: no matrix product", g["graph"]);
    }
    assert_eq!(graphs[2]["rows"], 4);
    // The shipped head spells its softmax out: tract's Softmax op runs row by row on x86.
    let head_ops: Vec<&str> = graphs[2]["nodes"].as_array().unwrap().iter().map(|n| n["op"].as_str().unwrap()).collect();
    assert!(!head_ops.iter().any(|op| op.contains("Softmax")), "{head_ops:?}");
}

#[test]
fn the_recurrent_graphs_keep_one_matrix_product_per_lstm_input_not_one_per_gate_and_input_part() {
    // tract's declutter would split the decoder's gate product by gate (PushSliceUp) and by the parts of its
    // concatenated input (ConcatThenEinsum): 20 products at 10 rows, each paying tract's cost per product.
    let v = profile_json("models/vg-jelly", 10);
    let products = |graph: &str| {
        let g = v["graphs"].as_array().unwrap().iter().find(|g| g["graph"] == graph).unwrap();
        let nodes = g["nodes"].as_array().unwrap();
        let names: Vec<&str> = nodes.iter().map(|n| n["name"].as_str().unwrap()).collect();
        assert!(!names.iter().any(|n| n.contains(".split-over-") || n.contains(".concat-einsum-")), "{graph}: {names:?}");
        nodes.iter().filter(|n| n["op"] == "OptMatMul").count()
    };
    // decoder: x W_ih, h W_hh, the attention scores and context, W_c on [context, h], W_o
    let decoder = products("decoder");
    assert!((5..=7).contains(&decoder), "decoder: {decoder} matrix products");
    assert!(products("encoder") > 0);
}

#[test]
fn the_decoder_packs_the_encoder_states_and_reads_the_mask_once_per_instruction_not_per_call() {
    for model in ["models/vg-jelly", "models/lo-jelly"] {
        let v = profile_json(model, 2);
        for g in v["graphs"].as_array().unwrap() {
            let once: Vec<&str> = g["once_per_instruction"].as_array().unwrap().iter().map(|n| n["name"].as_str().unwrap()).collect();
            if g["graph"] != "decoder" {
                assert!(once.is_empty(), "{model} {}: {once:?}", g["graph"]);
                continue;
            }
            // the attention's two products read the states packed once; the mask's sum and its scores offset too
            assert_eq!(once.iter().filter(|n| n.contains(".pack_")).count(), 2, "{model}: {once:?}");
            assert!(once.iter().any(|n| n.contains("ReduceSum")), "{model}: {once:?}");
            // in the per-call plan the prelude's values arrive as inputs (sources named after the nodes that made them)
            let per_run: Vec<(&str, &str)> = g["nodes"].as_array().unwrap().iter().map(|n| (n["name"].as_str().unwrap(), n["op"].as_str().unwrap())).collect();
            let computed_twice: Vec<_> = per_run.iter().filter(|(name, op)| once.contains(name) && *op != "Source").collect();
            assert!(computed_twice.is_empty(), "{model}: computed per call as well: {computed_twice:?}");
            assert!(!per_run.iter().any(|(name, _)| *name == "states" || *name == "mask"), "{model}: the per-call plan still takes the states or the mask: {per_run:?}");
        }
    }
}

#[test]
fn the_small_rungs_run_the_kernels_that_tile_their_rows_exactly() {
    // tract's AMD cost model would pick 16x5 for 2 and 4 rows and 8x8 for 8 (runtime/src/kernels.rs).
    #[cfg(target_arch = "x86_64")]
    if !is_x86_feature_detected!("fma") || is_x86_feature_detected!("avx512f") {
        return; // kernels.rs speaks for AVX2 machines only
    }
    let want = |n: usize| match n {
        2 => Some("fma_mmm_f32_40x2"),
        4 | 8 => Some("fma_mmm_f32_24x4"),
        _ => None,
    };
    let mut seen = std::collections::BTreeSet::new();
    for rows in [2, 4, 8] {
        let v = profile_json("models/vg-jelly", rows);
        for graph in ["head", "decoder"] {
            let g = v["graphs"].as_array().unwrap().iter().find(|g| g["graph"] == graph).unwrap();
            for node in g["nodes"].as_array().unwrap().iter().filter(|n| n["op"] == "OptMatMul") {
                let info = node["info"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect::<Vec<_>>().join(" ");
                // "Mult: m:800 k:200 n:2 with [fma_mmm_f32_40x2]"
                let n: usize = info.split(" n:").nth(1).and_then(|t| t.split(' ').next()).and_then(|t| t.parse().ok())
                    .unwrap_or_else(|| panic!("{graph}: no n in {info}"));
                let kernel = info.split("with [").nth(1).and_then(|t| t.split(']').next()).unwrap_or_else(|| panic!("{info}"));
                if let Some(k) = want(n) {
                    assert_eq!(kernel, k, "{graph} at {rows} rows: {info}");
                    seen.insert(n);
                }
            }
        }
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), [2, 4, 8], "the decoder's products run on its rows");
    // The backbone's last convolution (morton.rs) runs over its 16 positions: four views of 2 x 2.
    let v = profile_json("models/vg-jelly", 1);
    let bb = v["graphs"].as_array().unwrap().iter().find(|g| g["graph"] == "backbone").unwrap();
    let infos: Vec<String> = bb["nodes"].as_array().unwrap().iter().filter(|n| n["op"] == "OptMatMul")
        .map(|n| n["info"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect::<Vec<_>>().join(" ")).collect();
    assert!(infos.iter().any(|i| i.contains(" n:16 with [fma_mmm_f32_24x4]")), "{infos:#?}");
}

#[test]
fn the_backbone_s_products_apply_its_relus_as_they_store() {
    // The products apply the ReLUs: in the product plan (morton.rs) directly; in tract's plan of convolutions, whose
    // reshape would leave each ReLU a pass of its own, through model.rs's ConvThenRelu.
    let v = profile_json("models/vg-jelly", 1);
    let bb = v["graphs"].as_array().unwrap().iter().find(|g| g["graph"] == "backbone").unwrap();
    let nodes = bb["nodes"].as_array().unwrap();
    let ops: Vec<&str> = nodes.iter().map(|n| n["op"].as_str().unwrap()).collect();
    assert!(!ops.iter().any(|o| o.contains("Max")), "a ReLU runs apart from its product: {ops:?}");
    let products: Vec<String> = nodes.iter().filter(|n| n["op"] == "OptMatMul")
        .map(|n| n["info"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect::<Vec<_>>().join(" ")).collect();
    // the two convolutions after the first three (which preprocessing runs: morton.rs's Stem takes the layers whose
    // input has at most 32 channels), each with its ReLU, and the mean over each view's blocks as a third product
    assert_eq!(products.len(), 3, "{products:#?}");
    assert_eq!(products.iter().filter(|p| p.contains("scalarMax >>> store")).count(), 2, "{products:#?}");
}

#[test]
fn profile_refuses_unknown_graphs_and_graphs_the_model_lacks_by_name() {
    let st = profile("models/vg-jelly", &["--graph", "nope"]);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("unknown graph \"nope\": use one of encoder, backbone, head, decoder"));
    let st = profile("models/lo-jelly", &["--graph", "head"]);
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("a language-only model has no head graph"));
}

#[test]
fn bench_wait_ms_sleeps_before_each_step_outside_the_timed_steps() {
    let t0 = std::time::Instant::now();
    let v = bench_model(&root().join("models/lo-jelly"), &["--latency", "--wait-ms", "100"]);
    let wall = t0.elapsed().as_secs_f64();
    assert_eq!(num(&v, "wait_ms_before_step"), 100.0);
    // bench_model's 30 steps after 3 warm-up
    assert!(wall >= 33.0 * 0.1, "33 steps in {wall:.2} s (0.8 s without waits): the 100 ms wait was not slept before each");
    assert!(num(&v, "stages.total.max_ms") < 100.0, "a timed step holds the wait: {}", v["stages"]["total"]);
    let st = Command::new(env!("CARGO_BIN_EXE_runtime")).current_dir(root()).args(["bench", "--wait-ms=nan"]).output().unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("--wait-ms NaN: give 0 to 60000 ms"), "{}", String::from_utf8_lossy(&st.stderr));
}

#[test]
fn bench_idle_ms_sleeps_before_each_instruction_outside_the_timed_steps() {
    let t0 = std::time::Instant::now();
    let v = bench_model(&root().join("models/lo-jelly"), &["--latency", "--idle-ms", "200"]);
    let wall = t0.elapsed().as_secs_f64();
    let episodes = v["actions"].as_array().unwrap().len();
    assert!(episodes >= 2, "{episodes} episodes");
    assert_eq!(num(&v, "idle_ms_before_instruction"), 200.0);
    assert!(wall >= 0.2 * episodes as f64, "{episodes} episodes in {wall:.2} s: the 200 ms idle was not slept before each");
    assert!(num(&v, "stages.total.max_ms") < 200.0, "a timed step holds the idle sleep: {}", v["stages"]["total"]);
    let st = Command::new(env!("CARGO_BIN_EXE_runtime")).current_dir(root()).args(["bench", "--idle-ms=-1"]).output().unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("--idle-ms -1: give 0 to 60000 ms"), "{}", String::from_utf8_lossy(&st.stderr));
}
