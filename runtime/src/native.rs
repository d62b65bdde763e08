//! The bench's native peer (feature `ort`): a model's graphs on onnxruntime's C API through the
//! `ort` crate, as a robot team running onnxruntime from C++ or Rust would, without Python's
//! per-call cost. Each graph becomes a `Plan`, so the navigator's step loop, beam and head cache
//! run unchanged on it and `bench --latency --ort` compares the engines stage by stage.
//!
//! Nothing is downloaded or linked at build time (`ort`'s `load-dynamic`): the library is the
//! one the pinned onnxruntime wheel ships (export/requirements.txt), opened at run time.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use ort::memory::Allocator;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{IoBinding, Session};
use ort::value::Tensor;
use tract_onnx::prelude::{DatumType, Datum};

use crate::plan::{Io, Plan};

/// Where the pinned wheel puts the library, from the project root (`.venv` is made by .ci/run).
pub const DEFAULT_LIB: &str = ".venv/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.32.0";

/// The library to load: `flag` (`--ort-lib`), else `$ORT_DYLIB_PATH`, else `DEFAULT_LIB`.
pub fn lib_path(flag: Option<&Path>) -> PathBuf {
    if let Some(p) = flag {
        return p.to_path_buf();
    }
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(DEFAULT_LIB),
    }
}

/// `ort`'s errors carry a builder or nothing that anyhow can hold; their text is what matters.
fn err<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

/// onnxruntime, loaded, and how its sessions are made: the settings of the Python peer
/// (`export/bench.py`): CPU, `threads` intra-op threads, one inter-op thread, sequential,
/// every graph optimisation.
#[derive(Clone)]
pub struct Ort {
    env: ort::environment::Environment,
    threads: usize,
    pub lib: PathBuf,
    pub version: String,
}

impl Ort {
    /// Loads the library at `lib` (once per process: a second call gets the first library).
    pub fn load(lib: &Path, threads: usize) -> Result<Ort> {
        if !lib.exists() {
            bail!(
                "onnxruntime library {} not found: install the pinned wheel (.venv/bin/pip install -r export/requirements.txt, \
                 onnxruntime==1.32.0), or name a libonnxruntime.so of 1.32 with --ort-lib PATH or ORT_DYLIB_PATH",
                lib.display()
            );
        }
        let builder = ort::init_from(lib).map_err(err(&format!("cannot load onnxruntime from {}", lib.display())))?;
        let env = builder.with_name("sailnav-bench").build().map_err(err("onnxruntime environment"))?;
        Ok(Ort { env, threads: threads.max(1), lib: lib.to_path_buf(), version: version_of(lib) })
    }

    pub fn name(&self) -> String {
        format!(
            "onnxruntime {} via ort {} (C API, CPU, intra_op_num_threads={}, inter_op_num_threads=1, sequential, ORT_ENABLE_ALL)",
            self.version,
            ort_version(),
            self.threads
        )
    }

    /// A session for `file` with B fixed to `batch` (a free-dimension override: each rung is
    /// planned for its own rows, as tract plans each rung with concrete shapes), its inputs and
    /// outputs bound once to tensors the plan owns.
    pub fn plan(&self, file: &Path, ins: &[Io], outs: &[Io], batch: usize) -> Result<OrtPlan> {
        let what = format!("onnxruntime session for {}", file.display());
        let session = Session::builder(&self.env)
            .map_err(err(&what))?
            .with_intra_threads(self.threads)
            .map_err(err(&what))?
            .with_inter_threads(1)
            .map_err(err(&what))?
            .with_parallel_execution(false)
            .map_err(err(&what))?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(err(&what))?
            .with_dimension_override("B", batch as i64)
            .map_err(err(&what))?
            .commit_from_memory(&with_fixed_dims(file, ins, outs)?)
            .map_err(err(&what))?;
        let mut binding = session.create_binding().map_err(err(&what))?;
        let alloc = Allocator::default();
        let mut inputs = Vec::with_capacity(ins.len());
        for io in ins {
            let mut t = if io.dtype == i64::datum_type() {
                Input::I64(Tensor::<i64>::new(&alloc, io.shape.clone()).map_err(err(&what))?)
            } else if io.dtype == f32::datum_type() {
                Input::F32(Tensor::<f32>::new(&alloc, io.shape.clone()).map_err(err(&what))?)
            } else {
                bail!("{what}: input {} is {:?}, not float32 or int64", io.name, io.dtype);
            };
            // onnxruntime's allocator does not clear; tract's inputs start at zero, and rows past
            // a round's hypotheses are never written.
            match &mut t {
                Input::F32(t) => t.extract_tensor_mut().1.fill(0.0),
                Input::I64(t) => t.extract_tensor_mut().1.fill(0),
            }
            // Bound once: a CPU tensor the session shares (not copies), so writes between runs
            // are what the next run reads.
            match &t {
                Input::F32(x) => binding.bind_input(&io.name, x),
                Input::I64(x) => binding.bind_input(&io.name, x),
            }
            .map_err(err(&what))?;
            inputs.push(t);
        }
        let mut outputs = Vec::with_capacity(outs.len());
        for io in outs {
            check_f32(io.dtype, &what, &io.name)?;
            let mut t = Tensor::<f32>::new(&alloc, io.shape.clone()).map_err(err(&what))?;
            binding.bind_output(&io.name, &mut t).map_err(err(&what))?;
            outputs.push(t);
        }
        Ok(OrtPlan { file: file.to_path_buf(), session, binding, inputs, outputs })
    }
}

/// The model's bytes with each input's and output's fixed dims set to the planned shape's. onnxruntime
/// refuses an input that differs from a fixed dim, and the decoder is planned shorter than the file
/// says along its token axis (model.rs, TOKEN_AXES); symbolic dims (B) stay for the session's override.
fn with_fixed_dims(file: &Path, ins: &[Io], outs: &[Io]) -> Result<Vec<u8>> {
    use prost::Message;
    use tract_onnx::pb::tensor_shape_proto::dimension::Value as DimValue;
    use tract_onnx::pb::type_proto::Value as TypeValue;
    let bytes = std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
    let mut model = tract_onnx::pb::ModelProto::decode(bytes.as_slice()).with_context(|| format!("{} is not an ONNX model", file.display()))?;
    let Some(graph) = model.graph.as_mut() else { bail!("{} has no graph", file.display()) };
    let mut changed = false;
    for (info, io) in graph.input.iter_mut().chain(graph.output.iter_mut()).filter_map(|v| {
        let io = ins.iter().chain(outs).find(|io| io.name == v.name)?;
        Some((v, io))
    }) {
        let Some(TypeValue::TensorType(t)) = info.r#type.as_mut().and_then(|t| t.value.as_mut()) else { continue };
        let Some(shape) = t.shape.as_mut() else { continue };
        for (d, &want) in shape.dim.iter_mut().zip(&io.shape) {
            if let Some(DimValue::DimValue(v)) = d.value.as_mut() {
                if *v != want as i64 {
                    *v = want as i64;
                    changed = true;
                }
            }
        }
    }
    Ok(if changed { model.encode_to_vec() } else { bytes })
}

fn check_f32(dtype: DatumType, what: &str, name: &str) -> Result<()> {
    if dtype != f32::datum_type() {
        bail!("{what}: output {name} is {dtype:?}; the contract's outputs are float32");
    }
    Ok(())
}

/// The version of the library as its file name says it (libonnxruntime.so.1.32.0), else as
/// onnxruntime's build string does.
fn version_of(lib: &Path) -> String {
    let name = lib.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    if let Some(v) = name.strip_prefix("libonnxruntime.so.") {
        return v.to_string();
    }
    let info = ort::info();
    info.split(|c: char| c == ',' || c.is_whitespace()).find_map(|w| w.strip_prefix("git-branch=rel-")).unwrap_or("?").to_string()
}

/// The `ort` crate's version, as Cargo.lock resolved it (build.rs).
fn ort_version() -> &'static str {
    env!("ORT_CRATE_VERSION")
}

enum Input {
    F32(Tensor<f32>),
    I64(Tensor<i64>),
}

/// One onnxruntime session with its inputs and outputs bound to tensors allocated at load
/// (`IoBinding`): a run reads the inputs in place and writes the outputs in place.
pub struct OrtPlan {
    file: PathBuf,
    session: Session,
    binding: IoBinding,
    inputs: Vec<Input>,
    outputs: Vec<Tensor<f32>>,
}

impl Plan for OrtPlan {
    fn input_f32(&mut self, ix: usize) -> Result<&mut [f32]> {
        match self.inputs.get_mut(ix) {
            Some(Input::F32(t)) => Ok(t.extract_tensor_mut().1),
            _ => bail!("{}: input {ix} is not a float32 input", self.file.display()),
        }
    }

    fn input_i64(&mut self, ix: usize) -> Result<&mut [i64]> {
        match self.inputs.get_mut(ix) {
            Some(Input::I64(t)) => Ok(t.extract_tensor_mut().1),
            _ => bail!("{}: input {ix} is not an int64 input", self.file.display()),
        }
    }

    fn run(&mut self) -> Result<()> {
        // The returned outputs are the bound tensors themselves; read through `outputs`.
        let file = &self.file;
        self.session.run_binding(&self.binding).map(drop).map_err(|e| anyhow::anyhow!("running {} on onnxruntime: {e}", file.display()))
    }

    fn output_f32(&self, ix: usize) -> Result<&[f32]> {
        let t = self.outputs.get(ix).with_context(|| format!("{}: no output {ix}", self.file.display()))?;
        Ok(t.extract_tensor().1)
    }
}
