//! The command line: every job's flags, in one place (clap derive). `main.rs` dispatches them.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "runtime", about = "sailnav: follow route instructions from camera frames")]
pub struct Cli {
    /// SAIL data directory (default: $SAIL_DIR, else ../shared/sail).
    #[arg(long, global = true)]
    pub sail: Option<PathBuf>,
    #[command(flatten)]
    pub heap: sailnav::heap::HeapArgs,
    #[command(subcommand)]
    pub job: Job,
}

#[derive(Subcommand)]
pub enum Job {
    /// Check the SAIL data: counts, gold action sequences and their replay.
    Check,
    /// Write the maps and gold episodes as JSON for export/ (training, fixtures).
    Dataset {
        #[arg(long, default_value = "build/data")]
        out: PathBuf,
    },
    /// Run the paper's protocol over a split: success (position and heading, position only).
    Eval {
        /// Model folder.
        #[arg(long, default_value = "models/vg-jelly")]
        model: PathBuf,
        /// train, dev or test.
        #[arg(long, default_value = "test")]
        split: String,
        /// Beam width K (1 = greedy).
        #[arg(long, default_value_t = 10)]
        beam: usize,
        /// Fold override (default: the model's held-out map).
        #[arg(long)]
        heldout: Option<String>,
        /// Only the first N episodes of the split.
        #[arg(long)]
        limit: Option<usize>,
        /// Write the report (every episode's actions and final pose) as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write per-episode pictures (map with gold and predicted route, attention) here.
        #[arg(long)]
        draw: Option<PathBuf>,
        /// Run the six fold models under models/ and print Table 1.
        #[arg(long)]
        all: bool,
        /// Folder holding the fold models (for --all).
        #[arg(long, default_value = "models")]
        models: PathBuf,
        /// Read frames from this folder (`render`'s layout, the model's image size) instead of
        /// the renderer; with --all (or a split over several maps) one subfolder per map:
        /// DIR/grid, DIR/jelly, DIR/l. Language-only models ignore it.
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Camera change on every frame: dark, bright, tint, blur or noise (all of them:
        /// `runtime robustness`), or random (a random camera per frame). Language-only models ignore it.
        #[arg(long)]
        perturb: Option<String>,
        /// Seed of --perturb noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Paragraphs of the held-out map, sentence by sentence (receding-horizon beam), with
        /// SAIL's P-k sentences and with the splitter (issue 11); with --all the six models.
        #[arg(long)]
        paragraphs: bool,
    },
    /// Every vg-* model under --models on its test half, clean and under each camera change
    /// (dark, bright, tint, blur, noise): success and the drop from clean.
    Robustness {
        #[arg(long, default_value = "models")]
        models: PathBuf,
        #[arg(long, default_value_t = 10)]
        beam: usize,
        /// The held-out half: test (the reported figures) or dev (to choose among models).
        #[arg(long, default_value = "test")]
        split: String,
        /// Seed of the noise change.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Frames folder with one subfolder per map (DIR/grid, DIR/jelly, DIR/l) instead of
        /// the renderer.
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Only the first N episodes of the half per model (a quick look; not the reported figures).
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Precompute a map's backbone features (every node x direction) for a model.
    Atlas {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        map: String,
        /// Output file (default: build/atlas/<model>-<map>.atlas).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Render every node x 4 absolute directions of a map (PNG + labels.json), plus optional
    /// seeded augmented views.
    Render {
        #[arg(long)]
        map: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 224)]
        size: u32,
        /// Extra views from random continuous poses along hallways (aug_00000.png, ...).
        #[arg(long, default_value_t = 0)]
        augment: usize,
        /// Seed of the augmented views and of --perturb noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Camera change on every frame written: dark, bright, tint, blur or noise (as
        /// `eval --perturb` applies it), or random (a random camera per frame, drawn as the
        /// generated worlds' views are: training the navigator on other cameras).
        #[arg(long)]
        perturb: Option<String>,
    },
    /// Generate seeded SAIL-like worlds and render randomised views of them (PNG, labels.json
    /// in `render`'s schema, worlds.json) for training a backbone on unseen maps.
    Worlds {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Number of worlds.
        #[arg(long, default_value_t = 100)]
        count: usize,
        /// Views per world.
        #[arg(long, default_value_t = 40)]
        views: usize,
        #[arg(long, default_value_t = 64)]
        size: u32,
        #[arg(long)]
        out: PathBuf,
    },
    /// Draw a top-down picture of a map, optionally with a route "[(x, y, h), ...]".
    Map {
        #[arg(long)]
        map: String,
        #[arg(long)]
        path: Option<String>,
        #[arg(long, default_value = "build/map.png")]
        out: PathBuf,
    },
    /// The on-robot daemon: instructions in, one action per valid frame set out, over iceoryx2.
    Daemon {
        #[arg(long)]
        model: PathBuf,
        /// Known map: receding-horizon beam over it (greedy without).
        #[arg(long)]
        map: Option<String>,
        /// Atlas file of the map (`runtime atlas`); built at start when missing.
        #[arg(long)]
        atlas: Option<PathBuf>,
        /// Service prefix.
        #[arg(long, default_value = sailnav::ipc::DEFAULT_ROBOT)]
        robot: String,
        /// Beam width (default: the manifest's with --map, 1 without).
        #[arg(long)]
        beam: Option<usize>,
        /// Frame size for language-only models (vg models: the manifest's image size).
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Frame sets older than this are stale.
        #[arg(long, default_value_t = 2000)]
        max_frame_age_ms: u64,
        /// Drop an instruction after this long without a valid frame set.
        #[arg(long, default_value_t = 30000)]
        frame_timeout_ms: u64,
        /// Busy-wait this long for the next frame set after each action before sleeping (0: sleep at
        /// once, freeing the core; wake-ups are then slower and the next step runs on cold caches).
        #[arg(long, default_value_t = sailnav::ipc::FRAMES_SPIN.as_micros() as u64)]
        spin_us: u64,
        /// Stay awake this long after an instruction's last action, for the next request (0:
        /// sleep at once; on this VM the steps after a sleep run slower).
        #[arg(long, default_value_t = sailnav::ipc::IDLE_SPIN.as_millis() as u64)]
        idle_spin_ms: u64,
        /// No per-step log lines.
        #[arg(long)]
        quiet: bool,
    },
    /// A simulated robot: renders its four views, publishes them, applies received actions.
    Sim {
        #[arg(long)]
        map: String,
        #[arg(long, default_value = sailnav::ipc::DEFAULT_ROBOT)]
        robot: String,
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Start pose "x,y,heading" (default: the first node, heading 0).
        #[arg(long)]
        start: Option<String>,
        /// Camera period while no instruction runs, ms (0: only when needed).
        #[arg(long, default_value_t = 100)]
        period_ms: u64,
        /// Publish at most N frame sets, then stay silent (a hung camera, for tests).
        #[arg(long)]
        max_frames: Option<u64>,
    },
    /// The sentence splitter (issue 11): with TEXT, print its sentences; without, compare it
    /// with SAIL's segmentation of every paragraph (the P-k single sentences).
    Split {
        text: Option<String>,
        /// Also list the paragraphs split differently from SAIL.
        #[arg(long)]
        verbose: bool,
    },
    /// Run a split through `sim` + `daemon` as separate processes; success like `eval`.
    Drive {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        map: String,
        #[arg(long, default_value = "test")]
        split: String,
        /// Beam width (default: the manifest's).
        #[arg(long)]
        beam: Option<usize>,
        #[arg(long)]
        atlas: Option<PathBuf>,
        #[arg(long)]
        heldout: Option<String>,
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long)]
        robot: Option<String>,
        /// Also run the offline `eval` beam and list the episodes that differ (with
        /// --paragraphs: `eval --paragraphs`, the splitter segmentation).
        #[arg(long)]
        compare: bool,
        /// The held-out map's paragraphs, each sent whole: the daemon splits and runs them.
        #[arg(long)]
        paragraphs: bool,
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(long, default_value = "build/drive")]
        logs: PathBuf,
    },
    /// Benchmark the IPC handoff latency of a frame set (published -> the receiver has it).
    BenchIpc {
        #[arg(long, default_value_t = 2000)]
        frames: usize,
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Internal: run as the receiving process.
        #[arg(long, hide = true)]
        sink: bool,
        /// The receiver's busy-wait after each frame set before it sleeps in the listener, µs (as `daemon --spin-us`).
        #[arg(long, default_value_t = sailnav::ipc::FRAMES_SPIN.as_micros() as u64)]
        spin_us: u64,
        #[arg(long, default_value = sailnav::ipc::DEFAULT_ROBOT)]
        robot: String,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Per-step latency by stage, allocations and peak RSS on real episodes, as on the robot
    /// (with --ort, beside onnxruntime).
    Bench {
        /// The robot's step loop (live frames + atlas with a beam): the default mode, named.
        #[arg(long, conflicts_with = "backbone_only")]
        latency: bool,
        /// Preprocessing + backbone alone, four frames per call (e.g. build/bench-resnet152).
        #[arg(long)]
        backbone_only: bool,
        /// Model folder (default: models/vg-jelly, else the first models/vg-*).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Beam width (default: the manifest's; 1 = greedy on live frames).
        #[arg(long)]
        beam: Option<usize>,
        #[arg(long, default_value_t = 300)]
        steps: usize,
        #[arg(long, default_value_t = 20)]
        warmup: usize,
        /// Map whose test half to run (default: the manifest's held-out map).
        #[arg(long)]
        heldout: Option<String>,
        /// Threads for tract's matrix products (default 1; more helps ResNet-sized backbones).
        #[arg(long)]
        threads: Option<usize>,
        /// Always run the backbone, even when the four views are the last run's.
        #[arg(long)]
        no_view_reuse: bool,
        /// Sleep this long before each instruction, untimed, as a robot idles between
        /// instructions (on this VM a core that slept runs the next steps slower).
        #[arg(long, default_value_t = 0.0, conflicts_with_all = ["backbone_only", "ipc"])]
        idle_ms: f64,
        /// Sleep this long before each step, untimed, as a robot waits for its camera's next frame
        /// set (a 10 Hz camera: 100); the daemon's steps all follow such a wait.
        #[arg(long, default_value_t = 0.0, conflicts_with_all = ["backbone_only", "ipc"])]
        wait_ms: f64,
        /// Measure through the daemon with the simulated camera in another process.
        #[arg(long)]
        ipc: bool,
        /// --ipc: the daemon's busy-wait for the next frame set, µs (default: the daemon's, `daemon --spin-us`).
        #[arg(long, requires = "ipc")]
        spin_us: Option<u64>,
        /// Also run the same loop on onnxruntime's C API (the native peer, side by side); needs
        /// a build with `--features ort`.
        #[arg(long, conflicts_with = "ipc")]
        ort: bool,
        /// Run N steps of the step loop and report the heap's high-water, RSS, page faults and p99 per
        /// 100 000 steps (the robot's loop for hours; see README)
        #[arg(long, value_name = "N", conflicts_with_all = ["ipc", "ort", "backbone_only"])]
        soak: Option<u64>,
        /// The libonnxruntime.so of --ort (default: $ORT_DYLIB_PATH, else the pinned wheel's in
        /// .venv/lib/python3.11/site-packages/onnxruntime/capi/).
        #[arg(long, requires = "ort")]
        ort_lib: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Fuzz what the runtime reads from outside (map XML, instruction JSON, manifest, frame gate, START requests):
    /// mutated valid inputs, counting panics and broken contracts; exits 1 when there are any
    Fuzz {
        /// Cases per target.
        #[arg(long, default_value_t = 100_000)]
        cases: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Only these targets (map-xml, instructions-json, manifest, frame-gate, instruction-request; default: all).
        #[arg(long)]
        target: Vec<String>,
        /// The model whose manifest and vocabulary are the valid inputs.
        #[arg(long, default_value = "models/vg-jelly")]
        model: PathBuf,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Where tract spends a graph run, node by node and per op kind (one thread).
    Profile {
        #[arg(long, default_value = "models/vg-jelly")]
        model: PathBuf,
        /// encoder, backbone, head or decoder (default: every graph of the model).
        #[arg(long)]
        graph: Option<String>,
        /// Rows of the head and decoder plans (a beam round's hypotheses).
        #[arg(long, default_value_t = 10)]
        rows: usize,
        /// The decoder's plan for an instruction of this many tokens (its token rung; default: max_tokens).
        #[arg(long)]
        tokens: Option<usize>,
        #[arg(long, default_value_t = 1000)]
        runs: usize,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Benchmark: render all node x direction frames of the three maps, multithreaded.
    BenchRender {
        #[arg(long, default_value_t = 224)]
        size: u32,
    },
}

