//! A model folder (`models/<name>/`): its manifest, checked against the files and the graphs,
//! and the four graphs planned by tract once, at load, with concrete shapes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;
use sha2::{Digest, Sha256};
use tract_onnx::prelude::*;

use crate::plan::{Io, Plan, TractPlan};
use crate::tokenizer::Vocab;

pub const FORMAT: &str = "sailnav-model/1";

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Visually grounded: backbone + head feed the decoder.
    Vg,
    /// Language only: the decoder sees the previous action and nothing else.
    Lo,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    Fixed(usize),
    /// A symbolic axis; only "B" (the batch = beam width) is allowed.
    Symbol(String),
}

#[derive(Clone, Debug, Deserialize)]
pub struct TensorSpec {
    pub dtype: String,
    pub shape: Vec<Dim>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    /// In graph order (serde_json keeps the file's key order).
    pub inputs: serde_json::Map<String, serde_json::Value>,
    pub outputs: serde_json::Map<String, serde_json::Value>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct TokenizerSpec {
    pub lowercase: String,
    pub token: String,
    pub vocab: String,
    pub pad_id: u32,
    pub unk_id: u32,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Dims {
    pub encoder_hidden: usize,
    pub decoder_hidden: usize,
    pub states: usize,
    #[serde(default)]
    pub feature: usize,
    #[serde(default)]
    pub visual: usize,
}

#[derive(Clone, Debug, Deserialize)]
pub struct ImageSpec {
    pub height: usize,
    pub width: usize,
    pub layout: String,
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

#[derive(Clone, Debug, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub name: String,
    pub kind: Kind,
    #[serde(default)]
    pub heldout: Option<String>,
    pub actions: Vec<String>,
    pub headings: Vec<u16>,
    #[serde(default)]
    pub views: Vec<String>,
    pub tokenizer: TokenizerSpec,
    pub max_tokens: usize,
    pub max_steps: usize,
    pub beam_width: usize,
    pub dims: Dims,
    #[serde(default)]
    pub image: Option<ImageSpec>,
    #[serde(default)]
    pub backbone: Option<serde_json::Value>,
    pub graphs: BTreeMap<String, GraphSpec>,
    pub files: BTreeMap<String, String>,
    #[serde(default)]
    pub training: Option<String>,
}

/// A manifest problem, naming the file and the field.
fn bad(file: &Path, field: &str, what: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{}: field {field}: {what}", file.display())
}

impl Manifest {
    /// The fold a run works on: `over` (a `--heldout` flag), else the manifest's held-out map.
    pub fn fold(&self, over: Option<&str>) -> Result<&'static str> {
        match (over, self.heldout.as_deref()) {
            (Some(h), _) | (None, Some(h)) => Ok(crate::sail::check_map_name(h)?),
            (None, None) => bail!("model {} names no held-out map; pass --heldout MAP", self.name),
        }
    }

    /// The beam width of a run: `over` (a `--beam` flag), else the manifest's when the map is
    /// known, else 1 (without a map no imagined pose can be observed).
    pub fn beam(&self, over: Option<usize>, map_known: bool) -> usize {
        over.unwrap_or(if map_known { self.beam_width } else { 1 })
    }

    pub fn load(dir: &Path) -> Result<Manifest> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {} (is {} a model folder? models/ holds one per model)", path.display(), dir.display()))?;
        Manifest::parse(&path, &text)
    }

    /// A manifest from its text (`path` names it in errors), checked against the contract's conventions.
    pub fn parse(path: &Path, text: &str) -> Result<Manifest> {
        let m: Manifest = serde_json::from_str(text).map_err(|e| anyhow::anyhow!("{}: not a sailnav manifest: {e}", path.display()))?;
        m.check(path)?;
        Ok(m)
    }

    /// Checks the fixed conventions of the contract; graphs are checked against their files
    /// at load.
    fn check(&self, path: &Path) -> Result<()> {
        if self.format != FORMAT {
            return Err(bad(path, "format", format!("{:?}, this runtime reads {FORMAT:?}", self.format)));
        }
        if self.actions != ["MOVE", "LEFT", "RIGHT", "STOP"] {
            return Err(bad(path, "actions", format!("{:?}, the contract fixes MOVE, LEFT, RIGHT, STOP", self.actions)));
        }
        if self.headings != [0, 90, 180, 270] {
            return Err(bad(path, "headings", format!("{:?}, the contract fixes 0, 90, 180, 270", self.headings)));
        }
        if self.tokenizer.lowercase != "ascii" || self.tokenizer.token != "[a-z0-9]+" {
            return Err(bad(path, "tokenizer", "this runtime implements ASCII lower-casing and [a-z0-9]+ tokens only"));
        }
        if self.max_steps == 0 || self.max_steps > crate::beam::MAX_STEPS {
            return Err(bad(path, "max_steps", format!("{} is outside 1..={}", self.max_steps, crate::beam::MAX_STEPS)));
        }
        if self.max_tokens == 0 || self.max_tokens > 1024 {
            return Err(bad(path, "max_tokens", format!("{} is outside 1..=1024", self.max_tokens)));
        }
        let needed: &[&str] = match self.kind {
            Kind::Vg => &["encoder", "backbone", "head", "decoder"],
            Kind::Lo => &["encoder", "decoder"],
        };
        for g in needed {
            let spec = self.graphs.get(*g).ok_or_else(|| bad(path, "graphs", format!("no {g} graph")))?;
            if !self.files.contains_key(&spec.file) {
                return Err(bad(path, "files", format!("{} (graph {g}) has no sha256 entry", spec.file)));
            }
        }
        if self.kind == Kind::Vg {
            let image = self.image.as_ref().ok_or_else(|| bad(path, "image", "missing for a visually grounded model"))?;
            if image.layout != "NCHW" {
                return Err(bad(path, "image.layout", format!("{:?}, expected \"NCHW\"", image.layout)));
            }
            if self.views != ["FRONT", "LEFT", "BACK", "RIGHT"] {
                return Err(bad(path, "views", format!("{:?}, the contract fixes FRONT, LEFT, BACK, RIGHT", self.views)));
            }
        }
        Ok(())
    }
}

/// sha256 of a file, lower-case hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let digest = Sha256::digest(&bytes);
    Ok(digest.iter().map(|b| format!("{b:02x}")).collect())
}

/// Which engine runs a model's graphs.
#[derive(Clone)]
pub enum Engine {
    /// The runtime's: tract, every graph planned with concrete shapes.
    Tract,
    /// onnxruntime through its C API (`bench --latency --ort`).
    #[cfg(feature = "ort")]
    Ort(crate::native::Ort),
}

impl Engine {
    /// The engine as a report names it.
    pub fn name(&self) -> String {
        match self {
            Engine::Tract => format!("tract {} (sailnav runtime)", env!("TRACT_VERSION")),
            #[cfg(feature = "ort")]
            Engine::Ort(o) => o.name(),
        }
    }
}

/// One graph of a model: its names and shapes as the manifest says, and the plan that runs it.
pub struct Graph {
    pub name: String,
    pub file: PathBuf,
    plan: Box<dyn Plan>,
    /// The backbone's pixel order and first layer when it is planned as products over a channel-major input in patch
    /// order (morton.rs): preprocessing runs them, tract the rest.
    stem: Option<crate::morton::Stem>,
    input_names: Vec<String>,
    input_shapes: Vec<Vec<usize>>,
    output_names: Vec<String>,
}

impl Graph {
    /// Loads `spec.file`, checks its inputs and outputs (names, order, dtypes, shapes with B =
    /// `batch`) against the manifest with tract, and plans it on `engine`. `tokens`: the decoder's
    /// token axis (`TOKEN_AXES`) planned that long instead of the manifest's max_tokens.
    /// `shared`: the packed weights of the model's plans so far (tract's plans hold them once).
    #[allow(clippy::too_many_arguments)]
    fn load(
        dir: &Path,
        manifest_path: &Path,
        name: &str,
        spec: &GraphSpec,
        batch: usize,
        tokens: Option<usize>,
        engine: &Engine,
        shared: &std::cell::RefCell<crate::plan::SharedWeights>,
    ) -> Result<Graph> {
        let file = dir.join(&spec.file);
        let field = |rest: &str| format!("graphs.{name}.{rest}");
        let parse_specs = |which: &str, map: &serde_json::Map<String, serde_json::Value>| -> Result<Vec<Io>> {
            map.iter()
                .map(|(k, v)| {
                    let t: TensorSpec = serde_json::from_value(v.clone()).map_err(|e| bad(manifest_path, &field(&format!("{which}.{k}")), e))?;
                    let dtype = match t.dtype.as_str() {
                        "float32" => f32::datum_type(),
                        "int64" => i64::datum_type(),
                        other => return Err(bad(manifest_path, &field(&format!("{which}.{k}.dtype")), format!("{other:?} is not float32 or int64"))),
                    };
                    let shape = t
                        .shape
                        .iter()
                        .map(|d| match d {
                            Dim::Fixed(n) => Ok(*n),
                            Dim::Symbol(s) if s == "B" => Ok(batch),
                            Dim::Symbol(s) => Err(bad(manifest_path, &field(&format!("{which}.{k}.shape")), format!("unknown axis {s:?} (only \"B\")"))),
                        })
                        .collect::<Result<Vec<_>>>()?;
                    Ok(Io { name: k.clone(), dtype, shape })
                })
                .collect()
        };
        let mut ins = parse_specs("inputs", &spec.inputs)?;
        let mut outs = parse_specs("outputs", &spec.outputs)?;
        if let Some(t) = tokens {
            for io in ins.iter_mut().chain(outs.iter_mut()).filter(|io| TOKEN_AXES.contains(&io.name.as_str())) {
                if io.shape.len() < 2 {
                    return Err(bad(manifest_path, &field(&io.name), format!("shape {:?} has no token axis (axis 1)", io.shape)));
                }
                io.shape[1] = t;
            }
        }

        // The proto is read once: tract's model is made from it, and so is the backbone's product plan (morton.rs).
        let onnx = tract_onnx::onnx();
        let cannot = |e: anyhow::Error| anyhow::anyhow!("cannot load {} as ONNX: {e}", file.display());
        let proto = onnx.proto_model_for_path(&file).map_err(cannot)?;
        let parsed = onnx.parse(&proto, file.parent().and_then(|d| d.to_str())).map_err(cannot)?;
        if !parsed.unresolved_inputs.is_empty() {
            return Err(cannot(anyhow::anyhow!("inputs {:?} are used but never defined", parsed.unresolved_inputs)));
        }
        let mut model = parsed.model;
        let names: Vec<String> = model.input_outlets()?.iter().map(|o| model.node(o.node).name.clone()).collect();
        let want: Vec<&String> = ins.iter().map(|i| &i.name).collect();
        if names.iter().collect::<Vec<_>>() != want {
            return Err(bad(manifest_path, &field("inputs"), format!("{want:?}, but {} has inputs {names:?}", file.display())));
        }
        let out_names: Vec<String> =
            model.output_outlets()?.iter().map(|o| model.outlet_label(*o).map(str::to_string).unwrap_or_else(|| model.node(o.node).name.clone())).collect();
        let want: Vec<&String> = outs.iter().map(|o| &o.name).collect();
        if out_names.iter().collect::<Vec<_>>() != want {
            return Err(bad(manifest_path, &field("outputs"), format!("{want:?}, but {} has outputs {out_names:?}", file.display())));
        }
        for (i, io) in ins.iter().enumerate() {
            model.set_input_fact(i, InferenceFact::dt_shape(io.dtype, io.shape.as_slice()))?;
        }
        // A backbone of 2x2 stride-2 convolutions runs as products over a channel-major input in patch order (morton.rs); any other
        // graph, and every graph of the native peer, as the file says.
        let morton = match (name, engine, ins.first().map(|i| i.shape.as_slice())) {
            ("backbone", Engine::Tract, Some(&[v, 3, h, w])) => crate::morton::plan(&proto, &file, v, h, w)?,
            _ => None,
        };
        // Not held while tract optimises: beside the model, the file's bytes raised the load's heap peak by 6 MiB.
        drop(proto);
        let (typed, stem, plan_ins) = match morton {
            Some((typed, stem)) => {
                let shape = typed.input_fact(0)?.shape.as_concrete().context("the backbone's product plan has a symbolic input")?.to_vec();
                (typed, Some(stem), Some(vec![Io { name: ins[0].name.clone(), dtype: f32::datum_type(), shape }]))
            }
            None => {
                let typed = optimize(model, name)
                    .map_err(|e| anyhow::anyhow!("{}: tract cannot plan it with the manifest's input shapes ({}): {e}", file.display(), field("inputs")))?;
                (typed, None, None)
            }
        };
        for (i, io) in outs.iter().enumerate() {
            let fact = typed.output_fact(i)?;
            let got = fact.shape.as_concrete().map(|s| s.to_vec());
            if fact.datum_type != io.dtype || got.as_deref() != Some(io.shape.as_slice()) {
                return Err(bad(
                    manifest_path,
                    &field(&format!("outputs.{}", io.name)),
                    format!("{:?} {:?}, but {} computes {:?} {:?}", io.dtype, io.shape, file.display(), fact.datum_type, fact.shape),
                ));
            }
        }
        let plan: Box<dyn Plan> = match engine {
            Engine::Tract => {
                // The decoder's encoder states and mask are written once per instruction (Navigator::begin).
                let per_instruction: Vec<usize> =
                    if name == "decoder" { ins.iter().enumerate().filter(|(_, io)| PER_INSTRUCTION.contains(&io.name.as_str())).map(|(ix, _)| ix).collect() } else { Vec::new() };
                Box::new(TractPlan::new(typed, &file, plan_ins.as_deref().unwrap_or(&ins), &per_instruction, &mut shared.borrow_mut())?)
            }
            // The graph was checked above; onnxruntime plans it from the file on its own.
            #[cfg(feature = "ort")]
            Engine::Ort(o) => Box::new(o.plan(&file, &ins, &outs, batch)?),
        };
        Ok(Graph {
            name: name.to_string(),
            file,
            plan,
            stem,
            input_names: ins.iter().map(|i| i.name.clone()).collect(),
            input_shapes: ins.into_iter().map(|i| i.shape).collect(),
            output_names: outs.into_iter().map(|o| o.name).collect(),
        })
    }

    pub fn input_index(&self, name: &str) -> Result<usize> {
        self.input_names.iter().position(|n| n == name).with_context(|| format!("{}: no input {name:?}", self.file.display()))
    }

    pub fn output_index(&self, name: &str) -> Result<usize> {
        self.output_names.iter().position(|n| n == name).with_context(|| format!("{}: no output {name:?}", self.file.display()))
    }

    /// The writable buffer of input `ix`.
    pub fn input_f32(&mut self, ix: usize) -> Result<&mut [f32]> {
        self.plan.input_f32(ix)
    }

    pub fn input_i64(&mut self, ix: usize) -> Result<&mut [i64]> {
        self.plan.input_i64(ix)
    }

    /// Runs the plan on the current inputs. Outputs stay readable until an input is written.
    pub fn run(&mut self) -> Result<()> {
        self.plan.run()
    }

    /// The per-instruction inputs (`PER_INSTRUCTION`) are written: do now the work that depends on them alone.
    pub fn prepare(&mut self) -> Result<()> {
        self.plan.prepare()
    }

    /// Each node's mean time over `runs` runs on the current inputs (tract only).
    pub fn profile(&mut self, runs: usize) -> Result<Vec<crate::plan::NodeTime>> {
        self.plan.profile(runs)
    }

    pub fn output_f32(&self, ix: usize) -> Result<&[f32]> {
        self.plan.output_f32(ix)
    }
}

/// The decoder's inputs and output along the instruction's tokens (axis 1): the encoder's states, their
/// mask and the attention over them. The graph has no other tie to max_tokens (the mask's sum and the
/// softmax run over the axis; a masked token's attention is exactly 0), so one ONNX file plans at any
/// length and gives the same numbers for the instruction's own tokens.
pub const TOKEN_AXES: [&str; 3] = ["states", "mask", "attention"];

/// The decoder's inputs that hold for a whole instruction: the encoder's states and the tokens' mask.
pub const PER_INSTRUCTION: [&str; 2] = ["states", "mask"];

/// Token lengths the decoder is also planned for, below max_tokens: 93-95 % of SAIL's instructions
/// have at most 16 tokens, and the attention's products and the packing of the states scale with it.
const TOKEN_RUNGS: [usize; 1] = [16];

/// A loaded model: manifest, vocabulary and planned graphs.
///
/// The head and decoder are planned once per rung of a small ladder of batch sizes (1, 2, 4, 8,
/// up to the beam width): a round scores only its unfinished hypotheses, and the smallest plan
/// that holds them does the least work. The decoder is planned again per token rung (16, then
/// max_tokens): an instruction runs the shortest that holds its tokens. All plans are made at load.
pub struct Model {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub vocab: Vocab,
    pub encoder: Graph,
    pub backbone: Option<Graph>,
    /// One per rung of `rungs` (empty for a language-only model).
    pub heads: Vec<Graph>,
    /// `decoders[token rung][rung]`: one per rung of `token_rungs` and of `rungs`.
    pub decoders: Vec<Vec<Graph>>,
    /// Tokens of each token rung's decoders, ascending; the last is max_tokens.
    token_rungs: Vec<usize>,
    /// Rows of each rung's plans, ascending; the last is the beam width.
    rungs: Vec<usize>,
    /// The beam width: rows of the widest plans.
    beam: usize,
    /// Bytes of packed weights the tract plans hold, and of them the bytes held once (`plan::SharedWeights`).
    pub packed_weights: (usize, usize),
}

/// What one `backbone_features` call did.
#[derive(Clone, Copy, Debug, Default)]
pub struct BackboneCall {
    /// u8 frames → normalised f32 input.
    pub preprocess: std::time::Duration,
    /// The tract run and the copy of its output.
    pub backbone: std::time::Duration,
    /// Allocations (count, bytes) inside the tract run, when a counter is installed (`probe`).
    pub tract_allocs: (u64, u64),
}

/// Sets how many threads tract's matrix products (convolutions included: they are lowered to
/// them) may use, process-wide. 1 = tract's default, single-threaded.
pub fn set_threads(n: usize) {
    use tract_linalg::multithread::{set_default_executor, Executor};
    set_default_executor(if n <= 1 { Executor::SingleThread } else { Executor::multithread(n) });
}

impl Model {
    /// Loads `dir`, checks every file's sha256 and every graph against the manifest, and plans
    /// the head and decoder for up to `beam` rows (the beam width; 1 for greedy).
    pub fn load(dir: &Path, beam: usize) -> Result<Model> {
        Model::load_with(dir, Manifest::load(dir)?, beam)
    }

    /// `load` with the manifest the caller already read (and resolved the run's beam from).
    pub fn load_with(dir: &Path, manifest: Manifest, beam: usize) -> Result<Model> {
        Model::load_on(dir, manifest, beam, &Engine::Tract)
    }

    /// `load_with` on another engine than tract (the bench's native peer).
    pub fn load_on(dir: &Path, manifest: Manifest, beam: usize, engine: &Engine) -> Result<Model> {
        ensure!(beam >= 1 && beam <= crate::beam::MAX_BEAM, "beam width {beam} is outside 1..={}", crate::beam::MAX_BEAM);
        let mpath = dir.join("manifest.json");
        for (file, want) in &manifest.files {
            let got = sha256_file(&dir.join(file)).map_err(|e| bad(&mpath, &format!("files.{file}"), e))?;
            if &got != want {
                return Err(bad(&mpath, &format!("files.{file}"), format!("sha256 {want}, but {} has {got} (corrupted or replaced; re-export the model)", dir.join(file).display())));
            }
        }
        let vocab = Vocab::load(&dir.join(&manifest.tokenizer.vocab))?;
        if vocab.pad != manifest.tokenizer.pad_id || vocab.unk != manifest.tokenizer.unk_id {
            return Err(bad(&mpath, "tokenizer.pad_id/unk_id", "does not match vocab.json"));
        }
        let shared = std::cell::RefCell::new(crate::plan::SharedWeights::default());
        let graph_of = |name: &str, rows: usize, tokens: Option<usize>| -> Result<Option<Graph>> {
            match manifest.graphs.get(name) {
                Some(spec) => Ok(Some(Graph::load(dir, &mpath, name, spec, rows, tokens, engine, &shared)?)),
                None => Ok(None),
            }
        };
        let graph = |name: &str, rows: usize| graph_of(name, rows, None);
        let mut rungs: Vec<usize> = [1, 2, 4, 8].into_iter().filter(|&b| b < beam).collect();
        rungs.push(beam);
        let encoder = graph("encoder", 1)?.expect("checked by Manifest::check");
        let mut token_rungs: Vec<usize> = TOKEN_RUNGS.into_iter().filter(|&t| t < manifest.max_tokens).collect();
        token_rungs.push(manifest.max_tokens);
        let decoders = token_rungs
            .iter()
            .map(|&t| {
                let tokens = (t < manifest.max_tokens).then_some(t);
                rungs.iter().map(|&b| Ok(graph_of("decoder", b, tokens)?.expect("checked by Manifest::check"))).collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        let (backbone, heads) = match manifest.kind {
            Kind::Vg => (graph("backbone", 1)?, rungs.iter().map(|&b| Ok(graph("head", b)?.expect("checked by Manifest::check"))).collect::<Result<Vec<_>>>()?),
            Kind::Lo => (None, Vec::new()),
        };
        let shared = shared.into_inner();
        let packed_weights = (shared.planned_bytes, shared.held_bytes);
        let model = Model { dir: dir.to_path_buf(), manifest, vocab, encoder, backbone, heads, decoders, token_rungs, rungs, beam, packed_weights };
        model.check_wiring(&mpath)?;
        Ok(model)
    }

    /// The graphs must fit each other: what the navigator will feed them.
    fn check_wiring(&self, mpath: &Path) -> Result<()> {
        let m = &self.manifest;
        let need = |g: &Graph, names: &[&str]| -> Result<()> {
            for n in names {
                if !g.input_names.iter().any(|x| x == n) && !g.output_names.iter().any(|x| x == n) {
                    bail!(bad(mpath, &format!("graphs.{}", g.name), format!("names no {n:?} (the contract requires it)")));
                }
            }
            Ok(())
        };
        need(&self.encoder, &["tokens", "states", "h0", "c0"])?;
        let mut dec = vec!["states", "mask", "prev_action", "h", "c", "log_probs", "h_out", "c_out", "attention"];
        if m.kind == Kind::Vg {
            dec.extend(["v", "heading"]);
            need(self.backbone.as_ref().unwrap(), &["images", "features"])?;
            need(&self.heads[0], &["u", "v"])?;
        }
        need(&self.decoders[0][0], &dec)?;
        let tokens = self.encoder.input_shapes[0].as_slice();
        if tokens != [1, m.max_tokens] {
            bail!(bad(mpath, "graphs.encoder.inputs.tokens", format!("shape {tokens:?}, expected [1, max_tokens = {}]", m.max_tokens)));
        }
        // The full-length decoders read the encoder's states as they are (the shorter ones a prefix).
        let full = &self.decoders[self.decoders.len() - 1][0];
        let want = [1, m.max_tokens, m.dims.states];
        for (input, shape) in [("states", &want[..]), ("mask", &want[..2])] {
            let got = full.input_shapes[full.input_index(input)?].as_slice();
            if got != shape {
                bail!(bad(mpath, &format!("graphs.decoder.inputs.{input}"), format!("shape {got:?}, expected {shape:?} (max_tokens, dims.states)")));
            }
        }
        if let (Some(bb), Some(img)) = (&self.backbone, &m.image) {
            let s = bb.input_shapes[0].as_slice();
            if s != [4, 3, img.height, img.width] {
                bail!(bad(mpath, "graphs.backbone.inputs.images", format!("shape {s:?}, but image is {}x{} (expected [4, 3, H, W])", img.height, img.width)));
            }
        }
        Ok(())
    }

    pub fn kind(&self) -> Kind {
        self.manifest.kind
    }

    /// Runs every plan twice on its current inputs (zeros after load): each plan then holds its
    /// last turn's values, at its size, from the start, and the second run is a run while they are
    /// held, as every later one is. So a loop's heap high-water does not depend on which rungs its
    /// first steps happened to use (the daemon's warm-up, heap.rs): a full-length decoder that no
    /// warm-up instruction needed has run that way too. Outputs are overwritten by the next real
    /// run of each plan; call it before `begin`.
    pub fn run_every_plan(&mut self) -> Result<()> {
        for _ in 0..2 {
            self.encoder.run()?;
            if let Some(bb) = self.backbone.as_mut() {
                bb.run()?;
            }
            for g in self.heads.iter_mut().chain(self.decoders.iter_mut().flatten()) {
                g.run()?;
            }
        }
        Ok(())
    }

    /// The rung whose plans hold `rows` rows with the fewest to spare.
    pub fn rung(&self, rows: usize) -> usize {
        self.rungs.iter().position(|&b| b >= rows).unwrap_or(self.rungs.len() - 1)
    }

    /// The token rung whose decoders hold `tokens` tokens with the fewest to spare.
    pub fn token_rung(&self, tokens: usize) -> usize {
        self.token_rungs.iter().position(|&t| t >= tokens).unwrap_or(self.token_rungs.len() - 1)
    }

    /// Tokens of the decoders of token rung `tr`.
    pub fn tokens_of(&self, tr: usize) -> usize {
        self.token_rungs[tr]
    }

    /// The beam width the plans were made for (rows of the widest rung).
    pub fn beam(&self) -> usize {
        self.beam
    }

    pub fn image(&self) -> Option<&ImageSpec> {
        self.manifest.image.as_ref()
    }

    /// Width of one view's backbone features.
    pub fn feature_width(&self) -> usize {
        self.manifest.dims.feature
    }
}

impl Model {
    /// Runs the backbone on four frames (FRONT, LEFT, BACK, RIGHT; RGB bytes H × W × 3 each)
    /// and writes the 4 × F features into `out`. Normalisation as the manifest says. It runs on
    /// every call: the model keeps nothing between calls (reusing the features of the views seen
    /// last is the navigator's, `Navigator::set_view_reuse`).
    pub fn backbone_features(&mut self, frames: &[u8], out: &mut [f32]) -> Result<BackboneCall> {
        let img = self.manifest.image.as_ref().context("a language-only model has no backbone")?;
        let bb = self.backbone.as_mut().context("a language-only model has no backbone")?;
        let (h, w) = (img.height, img.width);
        ensure!(frames.len() == 4 * h * w * 3, "frame set has {} bytes, the model needs 4 x {w} x {h} x 3 = {}", frames.len(), 4 * h * w * 3);
        let f = self.manifest.dims.feature;
        ensure!(out.len() == 4 * f, "feature buffer of {} for 4 x {f} features", out.len());
        let mut call = BackboneCall::default();
        let t0 = std::time::Instant::now();
        preprocess(frames, img, bb.stem.as_ref(), bb.plan.input_f32(0)?);
        let t1 = std::time::Instant::now();
        call.preprocess = t1 - t0;
        let (a0, b0) = crate::probe::allocs();
        bb.run()?;
        let (a1, b1) = crate::probe::allocs();
        call.tract_allocs = (a1 - a0, b1 - b0);
        let feats = bb.output_f32(0)?;
        ensure!(out.len() == feats.len(), "feature buffer of {} for {} features", out.len(), feats.len());
        out.copy_from_slice(feats);
        call.backbone = t1.elapsed();
        Ok(call)
    }
}

/// u8 [view, H, W, RGB] → f32 [view, RGB, H, W], (x · scale − mean) / std per channel; with a `stem`, its first
/// layer's output on those values instead (morton.rs).
pub fn preprocess(frames: &[u8], img: &ImageSpec, stem: Option<&crate::morton::Stem>, out: &mut [f32]) {
    use tract_ndarray::{ArrayView4, ArrayViewMut4, Axis, Zip};
    let (h, w) = (img.height, img.width);
    if let Some(stem) = stem {
        // (x · scale − mean) / std as x · a + b
        stem.run(frames, &std::array::from_fn(|c| (img.scale / img.std[c], -img.mean[c] / img.std[c])), out);
        return;
    }
    let src = ArrayView4::from_shape((4, h, w, 3), frames).expect("checked by the caller: 4 views of H x W x 3");
    let mut dst = ArrayViewMut4::from_shape((4, 3, h, w), out).expect("the backbone's input is [4, 3, H, W]");
    for c in 0..3 {
        let (mean, std, scale) = (img.mean[c], img.std[c], img.scale);
        Zip::from(dst.index_axis_mut(Axis(1), c)).and(src.index_axis(Axis(3), c)).for_each(|o, &x| *o = (x as f32 * scale - mean) / std);
    }
}

/// tract's declutter passes that split one matrix product into several: by the parts of a concat feeding its
/// summed axis (`ConcatThenEinsum`: the LSTM's [v, heading, prev_action] input) and by the slices taken of its
/// output (`PushSliceUp`: the four gates). Right for large products; for the LSTM cells' small ones every split
/// product pays tract's fixed cost per product again, so the recurrent graphs keep one product per input and cell
/// (decoder at 10 rows 218-229 -> 144-154 us a call, encoder 1.9-2.5 -> 1.2-1.4 ms: `runtime profile`, runtime/PERFORMANCE.md "Eighth session").
/// The head and the backbone gain from them and keep them.
const SPLITTING_PASSES: [&str; 2] = ["PushSliceUp", "ConcatThenEinsum"];

/// tract's `into_optimized` (declutter, then codegen), without SPLITTING_PASSES for the recurrent graphs.
fn optimize(model: InferenceModel, graph: &str) -> TractResult<TypedModel> {
    let mut typed = model.into_typed()?;
    let mut declutter = tract_onnx::tract_core::optim::Optimizer::declutter();
    if matches!(graph, "encoder" | "decoder") {
        let before = declutter.passes.len();
        // The passes are private types: they are known by their Debug names, checked so that a tract upgrade that
        // renames them fails here instead of silently planning the split products again.
        declutter.passes.retain(|p| !SPLITTING_PASSES.iter().any(|n| format!("{p:?}").starts_with(n)));
        ensure!(before - declutter.passes.len() == SPLITTING_PASSES.len(), "tract's declutter no longer has the passes {SPLITTING_PASSES:?} (model.rs)");
    }
    declutter.session().optimize(&mut typed)?;
    if matches!(graph, "encoder" | "decoder") {
        crate::plan::run_pass(&mut typed, crate::lstm::JoinGateProducts)?;
        crate::plan::run_pass(&mut typed, crate::lstm::FuseCells)?;
        crate::plan::run_pass(&mut typed, crate::softmax::FuseSoftmax)?;
    }
    if graph == "backbone" {
        crate::plan::run_pass(&mut typed, ConvThenRelu)?;
    }
    typed.optimize()?;
    Ok(typed)
}

/// A convolution is planned as Im2col, a matrix product and a reshape of its output to the image's shape; the
/// ReLU after it comes after the reshape, so tract's fuse pass (which looks at a product's next node) leaves it a
/// pass of its own over the output. tract's fuse moves such a reshape below a plain elementwise op, but by then
/// codegen has made the ReLU a by-scalar op it no longer recognises. Planning the convolutions first and
/// moving their reshapes below the ReLUs lets the products apply the ReLU as they store.
#[derive(Clone, Debug, Default)]
struct ConvThenRelu;

impl tract_onnx::tract_core::optim::TypedPass for ConvThenRelu {
    fn reset(&mut self) -> TractResult<()> {
        Ok(())
    }

    fn next(
        &mut self,
        _: &mut tract_onnx::tract_core::optim::OptimizerSession,
        model: &TypedModel,
    ) -> TractResult<Option<TypedModelPatch>> {
        use tract_onnx::tract_core::ops::binary::TypedBinOp;
        use tract_onnx::tract_core::ops::cnn::Conv;
        use tract_onnx::tract_core::optim::change_axes::{node_axis_op, sink_axis_op};
        for id in model.eval_order()? {
            let node = model.node(id);
            if node.op_is::<Conv>() {
                if let Some(patch) = node.op.codegen(model, node)? {
                    return Ok(Some(patch));
                }
            }
            if node_axis_op(model, node)?.is_some() {
                if let &[next] = &*node.outputs[0].successors {
                    if model.node(next.node).op_as::<TypedBinOp>().is_some_and(|op| op.0.as_linalg_binop().is_some()) {
                        if let Some(patch) = sink_axis_op(model, node)? {
                            return Ok(Some(patch));
                        }
                    }
                }
            }
        }
        Ok(None)
    }
}
