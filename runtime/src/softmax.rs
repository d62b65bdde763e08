//! A softmax over short rows as one pass. The decoder's two softmaxes run over rows of 16 scores
//! (the attention) and of 4 actions (the output, whose log the graph takes next), ten rows a call.
//! tract runs three kernels a row (max, exp and sum, scale), each through its alignment buffer,
//! and boxes the three anew every call: 7.6 µs a decoder call for 200 values. `RowSoftmax` does
//! the same arithmetic in plain loops, and takes the log itself where the graph's next node is a
//! log (log-softmax: `x - max - ln Σ exp(x - max)`, finite where `ln(softmax)` would underflow to
//! −∞). Its exp and ln are the standard library's (correctly rounded to within an ulp), not
//! tract's polynomial kernels: its outputs differ from tract's by rounding, not by method
//! (runtime/PERFORMANCE.md, "Twenty-second session").

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::Ln;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};
use tract_onnx::tract_core::optim::{OptimizerSession, TypedPass};

/// Softmax (or, with `log`, log-softmax) over the last axis of an f32 tensor.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowSoftmax {
    pub log: bool,
}

impl Op for RowSoftmax {
    fn name(&self) -> StaticName {
        if self.log { "RowLogSoftmax".into() } else { "RowSoftmax".into() }
    }

    op_as_typed_op!();
}

impl EvalOp for RowSoftmax {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = args_1!(inputs);
        let len = *x.shape().last().context("RowSoftmax: a scalar input")?;
        let mut x = x.into_tensor();
        {
            let mut ram = x.try_as_plain_ram_mut()?;
            let xs = ram.as_slice_mut::<f32>()?;
            if len > 0 {
                for row in xs.chunks_exact_mut(len) {
                    softmax_row(row, self.log);
                }
            }
        }
        Ok(tvec!(x.into_tvalue()))
    }
}

fn softmax_row(row: &mut [f32], log: bool) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    if log {
        for x in row.iter_mut() {
            *x -= max;
            sum += x.exp();
        }
        let log_sum = sum.ln();
        row.iter_mut().for_each(|x| *x -= log_sum);
    } else {
        for x in row.iter_mut() {
            *x = (*x - max).exp();
            sum += *x;
        }
        let scale = sum.recip();
        row.iter_mut().for_each(|x| *x *= scale);
    }
}

impl TypedOp for RowSoftmax {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(inputs[0].without_value()))
    }

    as_op!();
}

/// Replaces every f32 softmax over the last axis of a decluttered graph by a `RowSoftmax`, taking in
/// the log that follows one (when nothing else reads the softmax itself).
#[derive(Clone, Debug, Default)]
pub struct FuseSoftmax;

impl TypedPass for FuseSoftmax {
    fn reset(&mut self) -> TractResult<()> {
        Ok(())
    }

    fn next(&mut self, _: &mut OptimizerSession, model: &TypedModel) -> TractResult<Option<TypedModelPatch>> {
        for id in model.eval_order()? {
            let node = model.node(id);
            let Some(op) = node.op_as::<Softmax>() else { continue };
            let fact = model.outlet_fact(node.inputs[0])?;
            let rank = fact.rank();
            if op.kind != SoftmaxKind::Softmax || op.quant_output_dt.is_some() || fact.datum_type != f32::datum_type()
                || rank == 0 || *op.axes != [rank - 1]
            {
                continue;
            }
            let out = OutletId::new(id, 0);
            let ln = match &*node.outputs[0].successors {
                [s] if !model.output_outlets()?.contains(&out) => Some(s.node)
                    .filter(|&n| model.node(n).op_as::<ElementWiseOp>().is_some_and(|ew| ew.0.is::<Ln>() && ew.1.is_none())),
                _ => None,
            };
            let mut patch = TypedModelPatch::default();
            let input = patch.tap_model(model, node.inputs[0])?;
            let fused = patch.wire_node(&node.name, RowSoftmax { log: ln.is_some() }, &[input])?[0];
            patch.shunt_outside(model, ln.map_or(out, |n| OutletId::new(n, 0)), fused)?;
            return Ok(Some(patch));
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::math;

    /// softmax over the last axis of a [rows, len] source, then (with `ln`) its log
    fn graph(rows: usize, len: usize, ln: bool) -> TypedModel {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([rows, len])).unwrap();
        let mut y = m.wire_node("softmax", Softmax::new(tvec!(1), None, SoftmaxKind::Softmax), &[x]).unwrap()[0];
        if ln {
            y = m.wire_node("ln", math::ln(), &[y]).unwrap()[0];
        }
        m.select_output_outlets(&[y]).unwrap();
        m
    }

    fn fused(mut m: TypedModel) -> (Vec<String>, TypedModel) {
        crate::plan::run_pass(&mut m, FuseSoftmax).unwrap();
        let m = m.into_compact().unwrap();
        (m.eval_order().unwrap().into_iter().map(|id| m.node(id).op.name().to_string()).collect(), m)
    }

    fn run(model: TypedModel, x: &[f32], rows: usize, len: usize) -> Vec<f32> {
        let plan = model.into_optimized().unwrap().into_runnable().unwrap();
        let x = tensor1(x).into_shape(&[rows, len]).unwrap();
        let out = plan.run(tvec!(x.into_tvalue())).unwrap();
        out[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec()
    }

    /// what PyTorch computes, in f64
    fn reference(x: &[f32], len: usize, log: bool) -> Vec<f64> {
        x.chunks(len).flat_map(|row| {
            let max = row.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
            let sum: f64 = row.iter().map(|&v| (v as f64 - max).exp()).sum();
            row.iter().map(move |&v| if log { v as f64 - max - sum.ln() } else { (v as f64 - max).exp() / sum })
        }).collect()
    }

    #[test]
    fn softmax_and_log_softmax_become_one_op_within_rounding_of_the_exact_values() {
        let (rows, len) = (10, 4);
        let x: Vec<f32> = (0..rows * len).map(|k| ((k * 13 % 17) as f32 - 8.0) * 1.7).collect();
        for ln in [false, true] {
            let (ops, m) = fused(graph(rows, len, ln));
            assert_eq!(ops, ["Source", if ln { "RowLogSoftmax" } else { "RowSoftmax" }], "ln {ln}");
            let got = run(m, &x, rows, len);
            let tract = run(graph(rows, len, ln), &x, rows, len);
            for (k, want) in reference(&x, len, ln).into_iter().enumerate() {
                assert!((got[k] as f64 - want).abs() <= 1e-6 * want.abs().max(1.0), "ln {ln}: {k}: {} vs {want}", got[k]);
                assert!((got[k] - tract[k]).abs() <= 1e-5 * tract[k].abs().max(1.0), "ln {ln}: {k}: {} vs tract's {}", got[k], tract[k]);
            }
        }
    }

    #[test]
    fn a_log_softmax_stays_finite_where_the_softmax_underflows() {
        let x = [0.0, -200.0, 5.0, 1.0];
        let (_, m) = fused(graph(1, 4, true));
        let got = run(m, &x, 1, 4);
        assert!(got.iter().all(|v| v.is_finite()), "{got:?}");
        assert!((got[1] - (-205.0 - (1.0f32 + (-4.0f32).exp() + (-5.0f32).exp()).ln())).abs() < 1e-3, "{got:?}");
    }

    #[test]
    fn a_softmax_read_besides_its_log_keeps_its_own_output() {
        let mut m = graph(2, 4, true);
        let s = m.node_by_name("softmax").unwrap().id;
        let mut outs = m.output_outlets().unwrap().to_vec();
        outs.push(OutletId::new(s, 0));
        m.select_output_outlets(&outs).unwrap();
        let (ops, _) = fused(m);
        assert!(ops.contains(&"RowSoftmax".to_string()) && ops.contains(&"Ln".to_string()), "{ops:?}");
    }
}
