//! The engine layer: what runs one ONNX graph for `model` (`Plan`), with tract's plan, the
//! runtime's engine. The bench's native peer (`native.rs`, feature `ort`) is the other `Plan`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use tract_linalg::mmm::EagerPackedInput;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::matmul::optimized::{MatMulOperand, OptMatMul, ProtoFusedSpec};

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
    /// The inputs that change once per instruction have been written: compute now what depends on them alone, so the
    /// runs that follow do not (tract's `Prelude`; a no-op where the engine has none).
    fn prepare(&mut self) -> Result<()> {
        Ok(())
    }
    /// Runs the graph `runs` times on the current inputs, timing each node (`runtime profile`).
    fn profile(&mut self, _runs: usize) -> Result<Vec<NodeTime>> {
        anyhow::bail!("per-node profiles are tract's: this engine has none")
    }
}

/// Runs one of the runtime's graph passes (lstm.rs, softmax.rs, model.rs) until it finds nothing more to change.
pub fn run_pass(model: &mut TypedModel, pass: impl tract_onnx::tract_core::optim::TypedPass + 'static) -> TractResult<()> {
    tract_onnx::tract_core::optim::Optimizer { passes: vec![Box::new(pass)], steps: None }.optimize(model)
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
    /// The node runs once per instruction (a prelude's, see `TractPlan`), not in every run.
    pub once_per_instruction: bool,
}

/// Each node's summed time over a profile's runs, by node id.
#[derive(Default)]
struct Timings(Vec<Option<(String, String, Vec<String>, f64)>>);

impl Timings {
    fn eval(
        &mut self,
        session: &tract_onnx::tract_core::plan::EvalContext,
        op_state: Option<&mut (dyn tract_onnx::tract_core::ops::OpState + 'static)>,
        node: &TypedNode,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let t = std::time::Instant::now();
        let out = tract_onnx::tract_core::plan::eval(session, op_state, node, inputs);
        if self.0.len() <= node.id {
            self.0.resize(node.id + 1, None);
        }
        let e = self.0[node.id].get_or_insert_with(|| (node.name.clone(), node.op.name().to_string(), node.op.info().unwrap_or_default(), 0.0));
        e.3 += t.elapsed().as_secs_f64();
        out
    }

    fn nodes(self, runs: usize, once_per_instruction: bool) -> impl Iterator<Item = NodeTime> {
        self.0.into_iter().enumerate().filter_map(move |(id, n)| {
            n.map(|(name, op, info, s)| NodeTime { id, name, op, info, seconds: s / runs.max(1) as f64, once_per_instruction })
        })
    }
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
    /// The inputs the plan reads, by index, in its input order (all of them, unless a prelude reads some alone).
    feeds: Vec<usize>,
    ran: bool,
    prelude: Option<Prelude>,
}

/// The nodes of a graph that read only inputs written once per instruction (and constants), planned apart: in the
/// decoder, packing the encoder states for the attention's two products and the mask's arithmetic, 11-12 µs of a
/// 72 µs call at two rows (`runtime profile --graph decoder --rows 2 --tokens 16`), which every call of the
/// instruction would otherwise repeat. Its values are the rest's last inputs, after the graph's own.
struct Prelude {
    state: TypedSimpleState,
    /// The graph's inputs it reads, by index.
    reads: Vec<usize>,
    values: Vec<Arc<Tensor>>,
    /// An input it reads was written since it last ran.
    stale: bool,
    /// Times it ran.
    runs: u64,
}

impl Prelude {
    /// Its inputs: copies (a few KiB), as a packed value may keep its input and the graph's own inputs must stay
    /// writable.
    fn inputs(&self, graph_inputs: &[Arc<Tensor>]) -> TVec<TValue> {
        self.reads.iter().map(|&ix| TValue::from_const(Arc::new(graph_inputs[ix].as_ref().clone()))).collect()
    }

    fn run(&mut self, inputs: &[Arc<Tensor>]) -> Result<()> {
        // The last instruction's values go first: the new ones take their place in the heap.
        self.values.clear();
        let ins = self.inputs(inputs);
        self.values.extend(self.state.run(ins)?.into_iter().map(|v| v.into_arc_tensor()));
        self.stale = false;
        self.runs += 1;
        Ok(())
    }
}

/// The packed constant matrices of a model's plans, each held once. tract packs a product's constant operand when it
/// plans the graph, so the decoder planned per rung of rows and of tokens (model.rs) held its weights once a plan:
/// vg-jelly's plans held 18.0 MiB of packed weights. Plans whose products pack alike (the same kernel's panel width:
/// the token rungs of one row rung, rows 4 and 8) now point at one copy.
#[derive(Default)]
pub struct SharedWeights {
    /// By a hash of what they hold.
    held: std::collections::HashMap<u64, Vec<EagerPackedInput>>,
    /// Packed bytes the plans hold (a copy shared within a plan counted once), and of them the bytes held once.
    pub planned_bytes: usize,
    pub held_bytes: usize,
}

impl SharedWeights {
    /// Points every packed constant operand of `model`'s products at the copy already held, where it holds the same
    /// matrix in the same layout; keeps the others as the first copy.
    pub fn share(&mut self, model: &mut TypedModel) {
        for node in &mut model.nodes {
            let Some(mm) = node.op_as_mut::<OptMatMul>() else { continue };
            for op in &mut mm.micro_ops {
                let ProtoFusedSpec::AddMatMul { a, b, .. } = op else { continue };
                for operand in [a, b] {
                    if let MatMulOperand::Const(v) = operand
                        && let Some(e) = v.downcast_mut::<EagerPackedInput>()
                    {
                        self.one(e);
                    }
                }
            }
        }
    }

    fn one(&mut self, e: &mut EagerPackedInput) {
        use std::hash::{Hash, Hasher};
        let Some(panels) = Panels::of(e) else {
            self.planned_bytes += e.packed.len();
            self.held_bytes += e.packed.len();
            return;
        };
        let mut h = std::collections::hash_map::DefaultHasher::new();
        panels.hash(&mut h);
        panels.panels(e).for_each(|p| p.hash(&mut h));
        let same = self.held.entry(h.finish()).or_default();
        match same.iter().find(|held| Panels::of(held) == Some(panels) && panels.panels(held).eq(panels.panels(e))) {
            Some(held) if Arc::ptr_eq(&held.packed, &e.packed) => {}
            Some(held) => {
                self.planned_bytes += e.packed.len();
                e.packed = held.packed.clone();
            }
            None => {
                self.planned_bytes += e.packed.len();
                self.held_bytes += e.packed.len();
                same.push(e.clone());
            }
        }
    }
}

/// The layout of a matrix packed by tract's `PackedFormat`: `mn` rows or columns in panels of `r`, each panel `k`
/// records of `r` values and then `end_padding_record` records that tract leaves unwritten (kernels read past the
/// last record), padded to `panel_bytes`. Two copies of one matrix differ in those bytes only.
#[derive(Clone, Copy, Debug, Hash, PartialEq, Eq)]
struct Panels {
    dt: DatumType,
    r: usize,
    k: usize,
    mn: usize,
    panel_bytes: usize,
    align: usize,
}

impl Panels {
    fn of(e: &EagerPackedInput) -> Option<Panels> {
        let f = e.fact.format.downcast_ref::<tract_linalg::pack::PackedFormat>()?;
        let p = Panels { dt: f.dt, r: f.r, k: e.fact.k, mn: e.mn, panel_bytes: e.panel_bytes, align: f.alignment_bytes };
        (p.panel_bytes >= p.written() && e.packed.len() == p.mn.div_ceil(p.r) * p.panel_bytes).then_some(p)
    }

    /// Bytes tract writes at the start of each panel.
    fn written(&self) -> usize {
        self.k * self.r * self.dt.size_of()
    }

    /// Each panel's written bytes.
    fn panels<'a>(&self, e: &'a EagerPackedInput) -> impl Iterator<Item = &'a [u8]> + 'a {
        let (panel, used) = (self.panel_bytes, self.written());
        e.packed.as_bytes().chunks(panel).map(move |c| &c[..used])
    }
}

/// Splits `model` at the values that depend only on the inputs `fixed` (by index) and constants: the rest, whose
/// inputs are the graph's inputs it still reads and then those values, and the prelude computing them with the
/// indices the rest reads. The model whole and None when no node but those inputs depends on them alone.
fn split(model: TypedModel, fixed: &[usize]) -> Result<(TypedModel, Option<(TypedModel, Vec<usize>)>)> {
    #[derive(Clone, Copy, PartialEq, PartialOrd)]
    enum Dep {
        Constant,
        Fixed,
        Varying,
    }
    let inputs = model.input_outlets()?.to_vec();
    let mut dep = vec![Dep::Constant; model.nodes().len()];
    for id in model.eval_order()? {
        let node = model.node(id);
        dep[id] = match inputs.iter().position(|o| o.node == id) {
            Some(ix) if fixed.contains(&ix) => Dep::Fixed,
            Some(_) => Dep::Varying,
            None => node.inputs.iter().map(|o| dep[o.node]).fold(Dep::Constant, |a, b| if b > a { b } else { a }),
        };
    }
    let is_input = |id: usize| inputs.iter().any(|o| o.node == id);
    let outputs = model.output_outlets()?;
    let mut cut: Vec<OutletId> = Vec::new();
    for node in model.nodes().iter().filter(|n| dep[n.id] == Dep::Fixed && !is_input(n.id)) {
        for (slot, out) in node.outputs.iter().enumerate() {
            let outlet = OutletId::new(node.id, slot);
            if out.successors.iter().any(|s| dep[s.node] == Dep::Varying) || outputs.contains(&outlet) {
                // compact() makes a cut node a source of its first output: only single-output nodes can be cut
                if node.outputs.len() != 1 || outputs.contains(&outlet) {
                    return Ok((model, None));
                }
                cut.push(outlet);
            }
        }
    }
    if cut.is_empty() {
        return Ok((model, None));
    }
    let mut prelude = model.clone();
    prelude.set_input_outlets(&fixed.iter().map(|&ix| inputs[ix]).collect::<Vec<_>>())?;
    prelude.select_output_outlets(&cut)?;
    let prelude = prelude.into_compact()?;
    let mut rest = model;
    // A cut node becomes a source: its edges from the prelude go, and compact() drops what only the prelude needs.
    for outlet in &cut {
        let from = rest.node(outlet.node).inputs.clone();
        for (slot, prev) in from.into_iter().enumerate() {
            let inlet = InletId::new(outlet.node, slot);
            rest.node_mut(prev.node).outputs[prev.slot].successors.retain(|s| *s != inlet);
        }
    }
    rest.set_input_outlets(&inputs.iter().chain(cut.iter()).copied().collect::<Vec<_>>())?;
    let mut rest = rest.into_compact()?;
    // An input only the prelude reads is no input of the rest: tract would hold its value (nothing it runs frees it).
    let now = rest.input_outlets()?.to_vec();
    let rest_outputs = rest.output_outlets()?.to_vec();
    let reads: Vec<usize> = (0..inputs.len()).filter(|&ix| !rest.outlet_successors(now[ix]).is_empty() || rest_outputs.contains(&now[ix])).collect();
    rest.set_input_outlets(&reads.iter().map(|&ix| now[ix]).chain(now[inputs.len()..].iter().copied()).collect::<Vec<_>>())?;
    Ok((rest.into_compact()?, Some((prelude, reads))))
}

impl TractPlan {
    /// `per_instruction`: the inputs (by index) that change once per instruction, whose work is done once
    /// (`Prelude`) when `prepare` is called after they are written.
    /// `shared`: the packed weights of the model's other plans, which this one's point at where they are the same.
    pub fn new(typed: TypedModel, file: &Path, ins: &[Io], per_instruction: &[usize], shared: &mut SharedWeights) -> Result<TractPlan> {
        let (mut typed, prelude) = split(typed, per_instruction).with_context(|| format!("{}: splitting off the per-instruction work", file.display()))?;
        shared.share(&mut typed);
        let (prelude, feeds) = match prelude {
            Some((mut prelude, feeds)) => {
                shared.share(&mut prelude);
                let state = TypedSimpleState::new(&prelude.into_runnable()?)?;
                (Some(Prelude { state, reads: per_instruction.to_vec(), values: Vec::new(), stale: true, runs: 0 }), feeds)
            }
            None => (None, (0..ins.len()).collect()),
        };
        let plan = typed.into_runnable()?;
        let state = TypedSimpleState::new(&plan)?;
        let inputs = ins
            .iter()
            .map(|io| {
                let t = if io.dtype == i64::datum_type() { Tensor::zero::<i64>(&io.shape)? } else { Tensor::zero::<f32>(&io.shape)? };
                Ok(Arc::new(t))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(TractPlan { file: file.to_path_buf(), state, inputs, feeds, ran: false, prelude })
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
        self.prepare()?;
        for (j, &ix) in self.feeds.iter().enumerate() {
            self.state.set_input(j, TValue::from_const(self.inputs[ix].clone()))?;
        }
        if let Some(p) = &self.prelude {
            for (j, v) in p.values.iter().enumerate() {
                self.state.set_input(self.feeds.len() + j, TValue::from_const(v.clone()))?;
            }
        }
        self.ran = true;
        Ok(())
    }

    /// Marks the prelude stale when it reads input `ix`, which is about to be written.
    fn writing(&mut self, ix: usize) {
        self.release();
        if let Some(p) = self.prelude.as_mut().filter(|p| p.reads.contains(&ix)) {
            p.stale = true;
        }
    }
}

impl Plan for TractPlan {
    fn input_f32(&mut self, ix: usize) -> Result<&mut [f32]> {
        self.writing(ix);
        let t = Arc::get_mut(&mut self.inputs[ix]).context("graph input still shared with tract")?;
        t.to_plain_array_view_mut::<f32>()?.into_slice().context("graph input is not contiguous")
    }

    fn input_i64(&mut self, ix: usize) -> Result<&mut [i64]> {
        self.writing(ix);
        let t = Arc::get_mut(&mut self.inputs[ix]).context("graph input still shared with tract")?;
        t.to_plain_array_view_mut::<i64>()?.into_slice().context("graph input is not contiguous")
    }

    fn prepare(&mut self) -> Result<()> {
        match self.prelude.as_mut().filter(|p| p.stale) {
            Some(p) => p.run(&self.inputs).with_context(|| format!("running {}'s per-instruction prelude", self.file.display())),
            None => Ok(()),
        }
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
        let (mut per_run, mut once) = (Timings::default(), Timings::default());
        for _ in 0..runs {
            if let Some(p) = self.prelude.as_mut() {
                let ins = p.inputs(&self.inputs);
                p.state
                    .run_plan_with_eval(ins, |session, op_state, node, inputs| once.eval(session, op_state, node, inputs))
                    .with_context(|| format!("profiling {}'s prelude", self.file.display()))?;
            }
            self.feed()?;
            self.state
                .exec_plan_with_eval(|session, op_state, node, inputs| per_run.eval(session, op_state, node, inputs))
                .with_context(|| format!("profiling {}", self.file.display()))?;
        }
        Ok(per_run.nodes(runs, false).chain(once.nodes(runs, true)).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::math;

    /// out = (fixed · 2 + 1) · varying: the product by 2 and the sum are the prelude's, the last product the rest's.
    fn graph() -> TypedModel {
        let mut m = TypedModel::default();
        let fixed = m.add_source("fixed", f32::fact([3])).unwrap();
        let varying = m.add_source("varying", f32::fact([3])).unwrap();
        let two = m.add_const("two", tensor1(&[2f32])).unwrap();
        let one = m.add_const("one", tensor1(&[1f32])).unwrap();
        let x = m.wire_node("double", math::mul(), &[fixed, two]).unwrap()[0];
        let x = m.wire_node("plus_one", math::add(), &[x, one]).unwrap()[0];
        let out = m.wire_node("times", math::mul(), &[x, varying]).unwrap()[0];
        m.select_output_outlets(&[out]).unwrap();
        m
    }

    fn io(name: &str) -> Io {
        Io { name: name.to_string(), dtype: f32::datum_type(), shape: vec![3] }
    }

    #[test]
    fn the_prelude_runs_once_per_write_of_its_inputs_and_the_rest_reads_its_values() {
        let mut plan = TractPlan::new(graph(), Path::new("test"), &[io("fixed"), io("varying")], &[0], &mut SharedWeights::default()).unwrap();
        assert!(plan.prelude.is_some(), "the two nodes on `fixed` alone are a prelude");
        assert_eq!(plan.feeds, vec![1], "the rest reads `varying` only");
        plan.input_f32(0).unwrap().copy_from_slice(&[1.0, 2.0, 3.0]);
        plan.prepare().unwrap();
        for (k, v) in [1.0f32, 10.0, -1.0].into_iter().enumerate() {
            plan.input_f32(1).unwrap().fill(v);
            plan.run().unwrap();
            assert_eq!(plan.output_f32(0).unwrap(), &[3.0 * v, 5.0 * v, 7.0 * v], "call {k}");
        }
        assert_eq!(plan.prelude.as_ref().unwrap().runs, 1, "writing `varying` does not run the prelude again");
        // a new value of `fixed` is seen by the next run, even without prepare
        plan.input_f32(0).unwrap().fill(0.0);
        plan.run().unwrap();
        assert_eq!(plan.output_f32(0).unwrap(), &[-1.0, -1.0, -1.0]);
        assert_eq!(plan.prelude.as_ref().unwrap().runs, 2);
    }

    #[test]
    fn a_graph_whose_fixed_inputs_feed_only_the_varying_part_has_no_prelude() {
        let plan = TractPlan::new(graph(), Path::new("test"), &[io("fixed"), io("varying")], &[1], &mut SharedWeights::default()).unwrap();
        assert!(plan.prelude.is_none(), "nothing depends on `varying` alone");
        assert_eq!(plan.feeds, vec![0, 1]);
    }

    /// y = x · w for x of `rows` × 24, planned as tract plans it (w packed into the product).
    fn product(w: &Tensor, rows: usize) -> TypedModel {
        use tract_onnx::tract_core::ops::einsum::EinSum;
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([rows, 24])).unwrap();
        let w = m.add_const("w", w.clone()).unwrap();
        let y = m.wire_node("y", EinSum::new("mk,kn->mn".parse().unwrap(), f32::datum_type()), &[x, w]).unwrap()[0];
        m.select_output_outlets(&[y]).unwrap();
        m.into_optimized().unwrap()
    }

    fn weights(seed: u32) -> Tensor {
        let v: Vec<f32> = (0..24 * 40).map(|i| ((i as u32 * 2654435761u32).wrapping_add(seed) >> 8) as f32 / (1u32 << 24) as f32 - 0.5).collect();
        tensor1(&v).into_shape(&[24, 40]).unwrap()
    }

    fn run(plan: &mut TractPlan, x: &[f32]) -> Vec<f32> {
        plan.input_f32(0).unwrap().copy_from_slice(x);
        plan.run().unwrap();
        plan.output_f32(0).unwrap().to_vec()
    }

    #[test]
    fn plans_of_one_matrix_hold_it_once_and_compute_what_they_computed_apart() {
        let (w, other) = (weights(1), weights(2));
        let x: Vec<f32> = (0..3 * 24).map(|i| (i % 7) as f32 - 3.0).collect();
        let ins = [Io { name: "x".into(), dtype: f32::datum_type(), shape: vec![3, 24] }];
        let mut shared = SharedWeights::default();
        let mut first = TractPlan::new(product(&w, 3), Path::new("a"), &ins, &[], &mut shared).unwrap();
        let after_one = (shared.planned_bytes, shared.held_bytes);
        assert!(after_one.0 > 0 && after_one.0 == after_one.1, "the first plan's packed weights are held: {after_one:?}");
        let mut second = TractPlan::new(product(&w, 3), Path::new("b"), &ins, &[], &mut shared).unwrap();
        assert_eq!(shared.planned_bytes, 2 * after_one.0);
        assert_eq!(shared.held_bytes, after_one.1, "the second plan of the same matrix holds no copy of its own");
        let mut third = TractPlan::new(product(&other, 3), Path::new("c"), &ins, &[], &mut shared).unwrap();
        assert_eq!(shared.held_bytes, 2 * after_one.1, "another matrix of the same shape is not taken for it");
        let mut apart = TractPlan::new(product(&w, 3), Path::new("d"), &ins, &[], &mut SharedWeights::default()).unwrap();
        let want = run(&mut apart, &x);
        assert_eq!(run(&mut first, &x), want);
        assert_eq!(run(&mut second, &x), want);
        let o = other.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec();
        let naive: Vec<f32> = (0..3).flat_map(|m| (0..40).map(move |n| (m, n))).map(|(m, n)| (0..24).map(|k| x[m * 24 + k] * o[k * 40 + n]).sum()).collect();
        for (a, b) in run(&mut third, &x).iter().zip(&naive) {
            assert!((a - b).abs() < 1e-4, "{a} against {b}");
        }
    }
}
