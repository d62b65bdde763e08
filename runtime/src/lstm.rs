//! The LSTM cell's gate arithmetic as one op. The exported cells compute
//! `gates = x·W + h·U + b`, then slice the four gates, apply three sigmoids and a tanh, and form
//! `c' = f·c + i·g` and `h' = o·tanh(c')`: thirteen nodes, each a pass over a few thousand floats
//! and most of them a tensor of their own. `LstmCell` does the same arithmetic, with tract's own
//! sigmoid and tanh kernels, in one pass over its rows, and its outputs are equal to the thirteen
//! nodes' to the bit: the decoder at ten rows runs 28 nodes instead of 39, 5 % faster
//! (runtime/PERFORMANCE.md, "Twenty-first session"). A cell whose state is a constant zero (the
//! encoder's first, where declutter has folded `f·c` away) keeps its nodes. `JoinGateProducts`, run
//! before, makes the decoder's `x·W + h·U` one product over `[x, h]` (PERFORMANCE.md, "Twenty-second
//! session").

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Slice, TypedConcat};
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::{Add, Mul, Tanh};
use tract_onnx::tract_core::ops::nn::Sigmoid;
use tract_onnx::tract_core::optim::{OptimizerSession, TypedPass};
use tract_linalg::routines::Func;

/// Inputs: the gates `[rows, 4H]` in PyTorch's order (input, forget, cell, output) before their
/// activations, and the cell state `[rows, H]`. Outputs: the new hidden state and cell state, `[rows, H]` each.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct LstmCell;

impl Op for LstmCell {
    fn name(&self) -> StaticName {
        "LstmCell".into()
    }

    op_as_typed_op!();
}

impl EvalOp for LstmCell {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (gates, c) = args_2!(inputs);
        let (rows, h) = (c.shape()[0], c.shape()[1]);
        ensure!(gates.shape() == [rows, 4 * h], "LstmCell: gates {:?} for a cell state {:?}", gates.shape(), c.shape());
        // The gates are the product's output and read by this op alone: activated in place, not copied.
        let mut gates = gates.into_tensor();
        let (sigmoid, tanh) = (Func::Sigmoid.ew_f32()?, Func::Tanh.ew_f32()?);
        let mut c_out = unsafe { Tensor::uninitialized::<f32>(&[rows, h])? };
        let mut h_out = unsafe { Tensor::uninitialized::<f32>(&[rows, h])? };
        {
            let mut gates_ram = gates.try_as_plain_ram_mut()?;
            let g = gates_ram.as_slice_mut::<f32>()?;
            let c_ram = c.try_as_plain_ram()?;
            let c = c_ram.as_slice::<f32>()?;
            let mut c_out_ram = c_out.try_as_plain_ram_mut()?;
            let c_out = c_out_ram.as_slice_mut::<f32>()?;
            let mut h_out_ram = h_out.try_as_plain_ram_mut()?;
            let h_out = h_out_ram.as_slice_mut::<f32>()?;
            for r in 0..rows {
                let row = &mut g[r * 4 * h..][..4 * h];
                sigmoid.run(&mut row[..2 * h])?;
                tanh.run(&mut row[2 * h..3 * h])?;
                sigmoid.run(&mut row[3 * h..])?;
                let (i, rest) = row.split_at(h);
                let (f, rest) = rest.split_at(h);
                let (cell, o) = rest.split_at(h);
                let (c, c_new, h_new) = (&c[r * h..][..h], &mut c_out[r * h..][..h], &mut h_out[r * h..][..h]);
                // as the graph: two products, then their sum, each rounded (no fused multiply-add)
                for j in 0..h {
                    c_new[j] = f[j] * c[j] + i[j] * cell[j];
                }
                h_new.copy_from_slice(c_new);
                tanh.run(h_new)?;
                for j in 0..h {
                    h_new[j] *= o[j];
                }
            }
        }
        Ok(tvec!(h_out.into_tvalue(), c_out.into_tvalue()))
    }
}

impl TypedOp for LstmCell {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let c = inputs[1].without_value();
        Ok(tvec!(c.clone(), c))
    }

    as_op!();
}

/// Joins a cell's two gate products, `x·Wᵀ + b + h·U`, into one, `[x, h]·[Wᵀ; U] + b`: the decoder's were two
/// products of 800 columns (k = 108 and k = 200, the second adding the first's output as it stores), 77 µs a call
/// at ten rows, and are one of k = 308. The sums run in another order: the gates differ by rounding.
#[derive(Clone, Debug, Default)]
pub struct JoinGateProducts;

impl TypedPass for JoinGateProducts {
    fn reset(&mut self) -> TractResult<()> {
        Ok(())
    }

    fn next(&mut self, _: &mut OptimizerSession, model: &TypedModel) -> TractResult<Option<TypedModelPatch>> {
        for id in model.eval_order()? {
            let Some(j) = gate_products(model, id) else { continue };
            let node = model.node(id);
            let mut patch = TypedModelPatch::default();
            // [x, h], x's own concat (the decoder's [v, heading, prev_action]) taken in where only this product reads it
            let parts: Vec<OutletId> = match model.node(j.x.node).op_as::<TypedConcat>() {
                Some(c) if c.axis == 1 && only_successor(model, j.x.node).is_some() => model.node(j.x.node).inputs.to_vec(),
                _ => vec![j.x],
            };
            let mut taps = patch.taps(model, &parts)?;
            taps.push(patch.tap_model(model, j.h)?);
            let xh = patch.wire_node(format!("{}.xh", node.name), TypedConcat::new(1), &taps)?[0];
            let w = patch.add_const(format!("{}.weights", node.name), Tensor::stack_tensors(0, &[j.w, j.u])?)?;
            let product = patch.wire_node(format!("{}.product", node.name), EinSum::new("mk,kn->mn".parse()?, f32::datum_type()), &[xh, w])?[0];
            let b = patch.add_const(format!("{}.bias", node.name), j.b)?;
            let gates = patch.wire_node(&node.name, tract_onnx::tract_core::ops::math::add(), &[product, b])?[0];
            patch.shunt_outside(model, OutletId::new(id, 0), gates)?;
            return Ok(Some(patch));
        }
        Ok(None)
    }
}

/// The operands of the gates `x·Wᵀ + b + h·U` (an Add of the bias-added input product and the recurrent product):
/// `w` is Wᵀ, [k_x, n], and `u` is U, [k_h, n].
struct GateProducts {
    x: OutletId,
    h: OutletId,
    w: Tensor,
    u: Tensor,
    b: Tensor,
}

fn gate_products(model: &TypedModel, id: usize) -> Option<GateProducts> {
    if !is_bin::<Add>(model, id) {
        return None;
    }
    let ins = &model.node(id).inputs;
    let konst = |o: OutletId| model.outlet_fact(o).ok()?.konst.clone();
    // read by one node and not an output: the joined product leaves nothing to compute it for
    let outputs = model.output_outlets().ok()?;
    let alone = |n: usize| only_successor(model, n).is_some() && !outputs.contains(&OutletId::new(n, 0));
    // (product, bias) of an Add whose other input is a constant
    let biased = |n: usize| -> Option<(usize, Tensor)> {
        if !is_bin::<Add>(model, n) {
            return None;
        }
        let i = &model.node(n).inputs;
        match (konst(i[0]), konst(i[1])) {
            (None, Some(b)) => Some((i[0].node, b.into_tensor())),
            (Some(b), None) => Some((i[1].node, b.into_tensor())),
            _ => None,
        }
    };
    // (variable operand, weights as [k, n]) of a plain f32 matrix product by a constant
    let product = |n: usize| -> Option<(OutletId, Tensor)> {
        let e = model.node(n).op_as::<EinSum>()?;
        if e.operating_dt != f32::datum_type() || e.q_params.is_some() || !alone(n) {
            return None;
        }
        let i = &model.node(n).inputs;
        let w = konst(*i.get(1)?)?.into_tensor();
        match e.axes.to_string().as_str() {
            "mk,kn->mn" => Some((i[0], w)),
            "mk,nk->mn" => Some((i[0], w.permute_axes(&[1, 0]).ok()?)),
            _ => None,
        }
    };
    let (ih, hh, (xw, b)) = [(ins[0].node, ins[1].node), (ins[1].node, ins[0].node)]
        .into_iter()
        .find_map(|(a, other)| Some((a, other, biased(a)?)))?;
    if !alone(ih) {
        return None;
    }
    let (x, w) = product(xw)?;
    let (h, u) = product(hh)?;
    let n = w.shape().get(1).copied();
    let rows = |o: OutletId| model.outlet_fact(o).ok()?.shape.as_concrete().map(|s| s.to_vec());
    let (rx, rh) = (rows(x)?, rows(h)?);
    if w.rank() != 2 || u.rank() != 2 || n != u.shape().get(1).copied() || rx.len() != 2 || rh.len() != 2 || rx[0] != rh[0]
        || b.shape() != [1, n?] || w.datum_type() != f32::datum_type() || u.datum_type() != f32::datum_type()
    {
        return None;
    }
    Some(GateProducts { x, h, w, u, b })
}

/// The nodes of one cell, found from the node computing its gates.
struct Cell {
    gates: OutletId,
    c: OutletId,
    c_new: OutletId,
    h_new: OutletId,
}

/// Replaces every LSTM cell of a decluttered graph by an `LstmCell` (before codegen: the gates'
/// product still fuses its bias and the recurrent product's sum).
#[derive(Clone, Debug, Default)]
pub struct FuseCells;

impl TypedPass for FuseCells {
    fn reset(&mut self) -> TractResult<()> {
        Ok(())
    }

    fn next(&mut self, _: &mut OptimizerSession, model: &TypedModel) -> TractResult<Option<TypedModelPatch>> {
        for id in model.eval_order()? {
            let Some(cell) = cell(model, id) else { continue };
            let mut patch = TypedModelPatch::default();
            let taps = patch.taps(model, &[cell.gates, cell.c])?;
            let out = patch.wire_node(format!("{}.lstm_cell", model.node(id).name), LstmCell, &taps)?;
            patch.shunt_outside(model, cell.h_new, out[0])?;
            patch.shunt_outside(model, cell.c_new, out[1])?;
            return Ok(Some(patch));
        }
        Ok(None)
    }
}

/// The cell whose gates node `id` computes, if its output feeds exactly the thirteen nodes of one cell
/// and nothing else depends on their intermediate values.
fn cell(model: &TypedModel, id: usize) -> Option<Cell> {
    let gates = OutletId::new(id, 0);
    let fact = model.outlet_fact(gates).ok()?;
    let shape = fact.shape.as_concrete()?;
    if fact.datum_type != f32::datum_type() || shape.len() != 2 || shape[1] % 4 != 0 || shape[1] == 0 {
        return None;
    }
    let h = shape[1] / 4;
    let succ = &model.node(id).outputs[0].successors;
    if succ.len() != 4 {
        return None;
    }
    // The four slices, by gate, each activated by one node that only the cell reads.
    let mut act = [None; 4];
    for s in succ {
        let node = model.node(s.node);
        let slice = node.op_as::<Slice>()?;
        let (start, end) = (slice.start.to_usize().ok()?, slice.end.to_usize().ok()?);
        if slice.axis != 1 || start % h != 0 || end != start + h || act[start / h].is_some() {
            return None;
        }
        let k = start / h;
        let a = only_successor(model, node.id)?;
        let ew = model.node(a).op_as::<ElementWiseOp>()?;
        let wanted = if k == 2 { ew.0.is::<Tanh>() } else { ew.0.is::<Sigmoid>() };
        if !wanted || ew.1.is_some() {
            return None;
        }
        act[k] = Some(a);
    }
    let [i, f, g, o] = act.map(|a| a.unwrap());
    // c' = f·c + i·g
    let mul_fc = only_successor(model, f).filter(|&m| is_bin::<Mul>(model, m))?;
    let mul_ig = only_successor(model, i).filter(|&m| is_bin::<Mul>(model, m))?;
    if only_successor(model, g)? != mul_ig || !inputs_are(model, mul_ig, i, g) {
        return None;
    }
    let c = other_input(model, mul_fc, f)?;
    if model.outlet_fact(c).ok()?.shape.as_concrete()? != [shape[0], h] {
        return None;
    }
    let add = only_successor(model, mul_fc).filter(|&a| is_bin::<Add>(model, a))?;
    if only_successor(model, mul_ig)? != add || !inputs_are(model, add, mul_fc, mul_ig) {
        return None;
    }
    // h' = o·tanh(c'): the one tanh reading c' (which may also be an output, or read elsewhere)
    let mut tanhs = model.node(add).outputs[0].successors.iter().filter(|s| {
        model.node(s.node).op_as::<ElementWiseOp>().is_some_and(|ew| ew.0.is::<Tanh>() && ew.1.is_none())
    });
    let t = tanhs.next()?.node;
    if tanhs.next().is_some() {
        return None;
    }
    let mul_h = only_successor(model, t).filter(|&m| is_bin::<Mul>(model, m))?;
    if only_successor(model, o)? != mul_h || !inputs_are(model, mul_h, o, t) {
        return None;
    }
    // every intermediate value is the cell's alone
    let outputs = model.output_outlets().ok()?;
    let inner = succ.iter().map(|s| s.node).chain([i, f, g, o, mul_fc, mul_ig, t]);
    if inner.into_iter().any(|n| outputs.contains(&OutletId::new(n, 0))) {
        return None;
    }
    Some(Cell { gates, c, c_new: OutletId::new(add, 0), h_new: OutletId::new(mul_h, 0) })
}

/// The node that alone reads node `id`'s only output.
fn only_successor(model: &TypedModel, id: usize) -> Option<usize> {
    match (&*model.node(id).outputs, model.node(id).outputs.first().map(|o| &*o.successors)) {
        ([_], Some([s])) => Some(s.node),
        _ => None,
    }
}

fn is_bin<Op: BinMiniOp>(model: &TypedModel, id: usize) -> bool {
    model.node(id).op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Op>() && b.1.is_none())
}

/// Node `id` has two inputs, the outputs of nodes `a` and `b` in either order.
fn inputs_are(model: &TypedModel, id: usize, a: usize, b: usize) -> bool {
    let ins: Vec<OutletId> = model.node(id).inputs.to_vec();
    let (a, b) = (OutletId::new(a, 0), OutletId::new(b, 0));
    ins == [a, b] || ins == [b, a]
}

/// Node `id`'s input other than node `known`'s output, where it has two of the same shape (no broadcast).
fn other_input(model: &TypedModel, id: usize, known: usize) -> Option<OutletId> {
    let ins = &model.node(id).inputs;
    let known = OutletId::new(known, 0);
    let other = match &**ins {
        [a, b] if *a == known => *b,
        [a, b] if *b == known => *a,
        _ => return None,
    };
    (model.outlet_fact(other).ok()?.shape == model.outlet_fact(known).ok()?.shape).then_some(other)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::{math, nn};

    /// One cell as the exported graphs have it after declutter, its gates (rows × 4H) a source.
    fn graph(rows: usize, h: usize) -> TypedModel {
        let mut m = TypedModel::default();
        let gates = m.add_source("gates", f32::fact([rows, 4 * h])).unwrap();
        let c = m.add_source("c", f32::fact([rows, h])).unwrap();
        let gate = |m: &mut TypedModel, k: usize| m.wire_node(format!("slice{k}"), Slice::new(1, k * h, (k + 1) * h), &[gates]).unwrap()[0];
        let (i, f, g, o) = (gate(&mut m, 0), gate(&mut m, 1), gate(&mut m, 2), gate(&mut m, 3));
        let i = m.wire_node("i", nn::sigmoid(), &[i]).unwrap()[0];
        let f = m.wire_node("f", nn::sigmoid(), &[f]).unwrap()[0];
        let g = m.wire_node("g", math::tanh(), &[g]).unwrap()[0];
        let o = m.wire_node("o", nn::sigmoid(), &[o]).unwrap()[0];
        let fc = m.wire_node("fc", math::mul(), &[f, c]).unwrap()[0];
        let ig = m.wire_node("ig", math::mul(), &[i, g]).unwrap()[0];
        let c_new = m.wire_node("c_new", math::add(), &[fc, ig]).unwrap()[0];
        let t = m.wire_node("t", math::tanh(), &[c_new]).unwrap()[0];
        let h_new = m.wire_node("h_new", math::mul(), &[o, t]).unwrap()[0];
        m.select_output_outlets(&[h_new, c_new]).unwrap();
        m
    }

    /// every output of the planned model
    fn run(model: TypedModel, inputs: &[Tensor]) -> Vec<Vec<f32>> {
        let plan = model.into_optimized().unwrap().into_runnable().unwrap();
        let out = plan.run(inputs.iter().map(|t| t.clone().into_tvalue()).collect()).unwrap();
        out.iter().map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec()).collect()
    }

    fn ops(model: &TypedModel) -> Vec<String> {
        model.eval_order().unwrap().into_iter().map(|id| model.node(id).op.name().to_string()).collect()
    }

    #[test]
    fn a_cell_becomes_one_op_whose_outputs_equal_the_graphs_to_the_bit() {
        // 37 columns a gate: rows start unaligned for the kernels, which then take their tails through a buffer
        let (rows, h) = (3, 37);
        let gates: Vec<f32> = (0..rows * 4 * h).map(|k| ((k * 13 % 17) as f32 - 8.0) / 2.0).collect();
        let c: Vec<f32> = (0..rows * h).map(|k| ((k * 7 % 23) as f32 - 11.0) / 4.0).collect();
        let mut fused = graph(rows, h);
        crate::plan::run_pass(&mut fused, FuseCells).unwrap();
        let fused = fused.into_compact().unwrap();
        let names = ops(&fused);
        assert_eq!(names.iter().filter(|n| *n == "LstmCell").count(), 1, "{names:?}");
        assert!(!names.iter().any(|n| n == "Slice" || n == "Sigmoid" || n == "Tanh"), "{names:?}");
        let inputs = [tensor1(&gates).into_shape(&[rows, 4 * h]).unwrap(), tensor1(&c).into_shape(&[rows, h]).unwrap()];
        let want = run(graph(rows, h), &inputs);
        let got = run(fused, &inputs);
        assert_eq!(got, want);
        assert!(want[0].iter().any(|v| v.abs() > 0.1), "the test's values are not all near zero: {:?}", want[0]);
    }

    #[test]
    fn a_cell_whose_gate_is_read_elsewhere_is_left_as_it_is() {
        let mut m = graph(2, 4);
        // the forget gate also an output: the fused op would not compute it
        let f = m.node_by_name("f").unwrap().id;
        let mut outs = m.output_outlets().unwrap().to_vec();
        outs.push(OutletId::new(f, 0));
        m.select_output_outlets(&outs).unwrap();
        crate::plan::run_pass(&mut m, FuseCells).unwrap();
        assert!(!ops(&m).iter().any(|n| n == "LstmCell"));
    }

    /// gates = x·Wᵀ + b + h·U as the exported decoder has it after declutter; x a concat of two sources
    fn gate_graph(rows: usize, n: usize) -> (TypedModel, Vec<Tensor>) {
        let (k1, k2, kh) = (3, 5, 7);
        let value = |len: usize, seed: usize| -> Vec<f32> { (0..len).map(|k| (((k + seed) * 13 % 17) as f32 - 8.0) / 8.0).collect() };
        let mut m = TypedModel::default();
        let a = m.add_source("a", f32::fact([rows, k1])).unwrap();
        let b = m.add_source("b", f32::fact([rows, k2])).unwrap();
        let h = m.add_source("h", f32::fact([rows, kh])).unwrap();
        let x = m.wire_node("x", TypedConcat::new(1), &[a, b]).unwrap()[0];
        let w = m.add_const("w", tensor1(&value(n * (k1 + k2), 1)).into_shape(&[n, k1 + k2]).unwrap()).unwrap();
        let u = m.add_const("u", tensor1(&value(kh * n, 2)).into_shape(&[kh, n]).unwrap()).unwrap();
        let bias = m.add_const("bias", tensor1(&value(n, 3)).into_shape(&[1, n]).unwrap()).unwrap();
        let xw = m.wire_node("xw", EinSum::new("mk,nk->mn".parse().unwrap(), f32::datum_type()), &[x, w]).unwrap()[0];
        let ih = m.wire_node("ih", math::add(), &[xw, bias]).unwrap()[0];
        let hh = m.wire_node("hh", EinSum::new("mk,kn->mn".parse().unwrap(), f32::datum_type()), &[h, u]).unwrap()[0];
        let gates = m.wire_node("gates", math::add(), &[ih, hh]).unwrap()[0];
        m.select_output_outlets(&[gates]).unwrap();
        let inputs = [(k1, 4), (k2, 5), (kh, 6)].map(|(k, seed)| tensor1(&value(rows * k, seed)).into_shape(&[rows, k]).unwrap());
        (m, inputs.to_vec())
    }

    #[test]
    fn a_cells_two_gate_products_become_one_over_the_joined_inputs_with_the_same_gates() {
        let (rows, n) = (3, 12);
        let (m, inputs) = gate_graph(rows, n);
        let mut joined = m.clone();
        crate::plan::run_pass(&mut joined, JoinGateProducts).unwrap();
        let joined = joined.into_compact().unwrap();
        let names = ops(&joined);
        assert_eq!(names.iter().filter(|n| *n == "EinSum").count(), 1, "{names:?}");
        assert_eq!(names.iter().filter(|n| *n == "Concat").count(), 1, "x's concat and [x, h] are one: {names:?}");
        let want = run(m, &inputs).remove(0);
        let got = run(joined, &inputs).remove(0);
        assert_eq!(got.len(), rows * n);
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "{k}: {g} vs {w}");
        }
        assert!(want.iter().any(|v| v.abs() > 0.5), "{want:?}");
    }

    #[test]
    fn gate_products_whose_input_product_is_read_elsewhere_stay_two() {
        for also_read in ["xw", "ih"] {
            let (mut m, _) = gate_graph(2, 8);
            let n = m.node_by_name(also_read).unwrap().id;
            let mut outs = m.output_outlets().unwrap().to_vec();
            outs.push(OutletId::new(n, 0));
            m.select_output_outlets(&outs).unwrap();
            crate::plan::run_pass(&mut m, JoinGateProducts).unwrap();
            let names = ops(&m);
            assert_eq!(names.iter().filter(|n| *n == "EinSum").count(), 2, "{also_read}: {names:?}");
            assert!(m.node_by_name("gates.xh").is_err(), "{also_read}: {names:?}");
        }
    }
}
