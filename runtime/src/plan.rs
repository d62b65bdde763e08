//! The engine layer: what runs one ONNX graph for `model` (`Plan`), with tract's plan, the
//! runtime's engine. The bench's native peer (`native.rs`, feature `ort`) is the other `Plan`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use tract_onnx::prelude::*;

/// What runs one graph: tract's plan in the runtime (`TractPlan`); with the `ort` feature, an
/// onnxruntime session for the bench's native peer (`native::OrtPlan`). Inputs and outputs are
/// buffers the plan allocates once and the caller writes and reads in place, so the navigator's
/// step loop is the same on either engine.
pub trait Plan: Send {
    /// The writable buffer of input `ix`.
    fn input_f32(&mut self, ix: usize) -> Result<&mut [f32]>;
    fn input_i64(&mut self, ix: usize) -> Result<&mut [i64]>;
    /// Runs the graph on the current inputs. Outputs stay readable until an input is written.
    fn run(&mut self) -> Result<()>;
    fn output_f32(&self, ix: usize) -> Result<&[f32]>;
    /// Runs the graph `runs` times on the current inputs, timing each node (`runtime profile`).
    fn profile(&mut self, _runs: usize) -> Result<Vec<NodeTime>> {
        anyhow::bail!("per-node profiles are tract's: this engine has none")
    }
}

/// One node's share of a graph run (`Plan::profile`): mean seconds per run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NodeTime {
    pub id: usize,
    pub name: String,
    pub op: String,
    /// tract's description of the node (for a matrix product: its m, k, n and the kernel it runs).
    pub info: Vec<String>,
    pub seconds: f64,
}

/// A graph input or output as the manifest declares it, with B resolved to the plan's rows.
pub struct Io {
    pub name: String,
    pub dtype: DatumType,
    pub shape: Vec<usize>,
}

/// One tract plan with its input tensors allocated once. Inputs are shared with tract as
/// `Arc`s so a step clones a pointer, never a buffer; they become writable again once the
/// previous turn's values are released.
pub struct TractPlan {
    file: PathBuf,
    state: TypedSimpleState,
    inputs: Vec<Arc<Tensor>>,
    ran: bool,
}

impl TractPlan {
    pub fn new(typed: TypedModel, file: &Path, ins: &[Io]) -> Result<TractPlan> {
        let plan = typed.into_runnable()?;
        let state = TypedSimpleState::new(&plan)?;
        let inputs = ins
            .iter()
            .map(|io| {
                let t = if io.dtype == i64::datum_type() { Tensor::zero::<i64>(&io.shape)? } else { Tensor::zero::<f32>(&io.shape)? };
                Ok(Arc::new(t))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(TractPlan { file: file.to_path_buf(), state, inputs, ran: false })
    }

    fn release(&mut self) {
        if self.ran {
            // Drops tract's references to the last turn's values, inputs included.
            let _ = self.state.reset_turn();
            self.ran = false;
        }
    }

    /// Hands the current inputs to tract for one run (a pointer each, no copy).
    fn feed(&mut self) -> Result<()> {
        self.release();
        for (ix, t) in self.inputs.iter().enumerate() {
            self.state.set_input(ix, TValue::from_const(t.clone()))?;
        }
        self.ran = true;
        Ok(())
    }
}

impl Plan for TractPlan {
    fn input_f32(&mut self, ix: usize) -> Result<&mut [f32]> {
        self.release();
        let t = Arc::get_mut(&mut self.inputs[ix]).context("graph input still shared with tract")?;
        t.to_plain_array_view_mut::<f32>()?.into_slice().context("graph input is not contiguous")
    }

    fn input_i64(&mut self, ix: usize) -> Result<&mut [i64]> {
        self.release();
        let t = Arc::get_mut(&mut self.inputs[ix]).context("graph input still shared with tract")?;
        t.to_plain_array_view_mut::<i64>()?.into_slice().context("graph input is not contiguous")
    }

    fn run(&mut self) -> Result<()> {
        self.feed()?;
        self.state.exec().with_context(|| format!("running {}", self.file.display()))
    }

    fn output_f32(&self, ix: usize) -> Result<&[f32]> {
        ensure!(self.ran, "{}: output read before run", self.file.display());
        Ok(self.state.output(ix)?.try_as_plain_ram()?.as_slice::<f32>()?)
    }

    fn profile(&mut self, runs: usize) -> Result<Vec<NodeTime>> {
        let mut total: Vec<Option<(String, String, Vec<String>, f64)>> = Vec::new();
        for _ in 0..runs {
            self.feed()?;
            self.state
                .exec_plan_with_eval(|session, op_state, node, inputs| {
                    let t = std::time::Instant::now();
                    let out = tract_onnx::tract_core::plan::eval(session, op_state, node, inputs);
                    if total.len() <= node.id {
                        total.resize(node.id + 1, None);
                    }
                    let e = total[node.id].get_or_insert_with(|| (node.name.clone(), node.op.name().to_string(), node.op.info().unwrap_or_default(), 0.0));
                    e.3 += t.elapsed().as_secs_f64();
                    out
                })
                .with_context(|| format!("profiling {}", self.file.display()))?;
        }
        Ok(total
            .into_iter()
            .enumerate()
            .filter_map(|(id, n)| n.map(|(name, op, info, s)| NodeTime { id, name, op, info, seconds: s / runs.max(1) as f64 }))
            .collect())
    }
}
