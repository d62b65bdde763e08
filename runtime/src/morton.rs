//! The backbone planned as plain matrix products, without Im2col.
//!
//! A backbone of non-overlapping 2×2 stride-2 convolutions, each followed by a ReLU, and then a mean over the image
//! (the shipped `--cnn patch` backbone) gathers no pixels once they arrive in Morton (Z) order within blocks of
//! 2^L × 2^L, L being the number of convolutions. Each output position's 2×2 patch is then four consecutive rows of
//! the layer below, stored position-major. So a layer is a reshape that moves no data, then one product of
//! [positions, 4 · C_in] by [4 · C_in, C_out], with the four views' positions stacked as rows. tract plans the ONNX
//! convolutions as Im2col plus a product per layer, and its Im2col, which gathers the patches of an NCHW image, was
//! 37 % of the call (`runtime profile --graph backbone`).
//!
//! The ONNX file and the contract are unchanged. Preprocessing writes the order (`Order`); the peers run the file.

use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math;
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

/// Where each pixel of a view goes: `rows[y · W + x]` is its row in the view's Morton order.
pub struct Order {
    pub rows: Vec<u32>,
}

impl Order {
    /// Blocks of 2^levels × 2^levels in row-major order, and Morton order inside each block, y's bit above x's at
    /// every level. A row's two lowest bits are then its place (dy, dx) in its 2×2 patch, and a row shifted right by
    /// 2 · l is its position after l layers.
    pub fn new(h: usize, w: usize, levels: u32) -> Order {
        let side = 1usize << levels;
        assert!(h % side == 0 && w % side == 0, "{h}x{w} is not made of {side}x{side} blocks");
        let mut rows = vec![0u32; h * w];
        for y in 0..h {
            for x in 0..w {
                let block = (y >> levels) * (w >> levels) + (x >> levels);
                let mut inner = 0usize;
                for b in 0..levels {
                    inner |= ((y >> b) & 1) << (2 * b + 1) | ((x >> b) & 1) << (2 * b);
                }
                rows[y * w + x] = (block << (2 * levels) | inner) as u32;
            }
        }
        Order { rows }
    }
}

/// One convolution as a product: weights [4 · C_in, C_out] (rows ordered dy, dx, then the input channel, as the
/// patch's rows are laid out) and biases [1, C_out].
struct Layer {
    name: String,
    weight: Tensor,
    bias: Tensor,
}

/// The layers of the graph at `file` when it is such a backbone (the ONNX nodes are Conv 2×2 stride 2 without pads
/// or groups, Relu, ..., ReduceMean over H and W), else `None`: it is then planned as the file says.
fn layers(proto: &pb::ModelProto, file: &Path) -> Result<Option<Vec<Layer>>> {
    let graph = proto.graph.as_ref().context("no graph")?;
    let init = |name: &str| -> Result<Option<Tensor>> {
        let Some(t) = graph.initializer.iter().find(|t| t.name == name) else { return Ok(None) };
        let path = file.parent().and_then(|p| p.to_str());
        Ok(Some(tract_onnx::tensor::load_tensor(&tract_onnx::data_resolver::FopenDataResolver, t, path)?))
    };
    let ints = |n: &pb::NodeProto, a: &str| -> Option<Vec<i64>> { n.attribute.iter().find(|x| x.name == a).map(|x| x.ints.clone()) };
    let int = |n: &pb::NodeProto, a: &str| -> Option<i64> { n.attribute.iter().find(|x| x.name == a).map(|x| x.i) };
    let (Some(input), [body @ .., last]) = (graph.input.first(), graph.node.as_slice()) else { return Ok(None) };
    if body.is_empty() || body.len() % 2 != 0 {
        return Ok(None);
    }
    let mut wire = input.name.clone();
    let mut channels = 3;
    let mut out = Vec::new();
    for pair in body.chunks(2) {
        let (conv, relu) = (&pair[0], &pair[1]);
        let plain = conv.op_type == "Conv"
            && conv.input.len() == 3
            && conv.input[0] == wire
            && ints(conv, "kernel_shape").as_deref() == Some(&[2, 2])
            && ints(conv, "strides").as_deref() == Some(&[2, 2])
            && ints(conv, "pads").is_none_or(|p| p.iter().all(|&x| x == 0))
            && ints(conv, "dilations").is_none_or(|d| d.iter().all(|&x| x == 1))
            && int(conv, "group").is_none_or(|g| g == 1)
            && conv.attribute.iter().all(|a| a.name != "auto_pad" || a.s.is_empty() || a.s == b"NOTSET")
            && relu.op_type == "Relu"
            && relu.input.first() == conv.output.first();
        if !plain {
            return Ok(None);
        }
        let (Some(w), Some(b)) = (init(&conv.input[1])?, init(&conv.input[2])?) else { return Ok(None) };
        let [cout, cin, 2, 2] = *w.shape() else { return Ok(None) };
        if cin != channels || b.shape() != [cout] || w.datum_type() != f32::datum_type() || b.datum_type() != f32::datum_type() {
            return Ok(None);
        }
        // [C_out, C_in, dy, dx] -> [dy, dx, C_in, C_out] -> [4 C_in, C_out]
        let weight = w.to_plain_array_view::<f32>()?.permuted_axes(vec![2, 3, 1, 0]).as_standard_layout().into_owned().into_shape_with_order(vec![4 * cin, cout])?.into_tensor();
        let bias = b.into_shape(&[1, cout])?;
        out.push(Layer { name: conv.name.clone(), weight, bias });
        wire = relu.output[0].clone();
        channels = cout;
    }
    let mean = last.op_type == "ReduceMean"
        && last.input.len() == 1
        && last.input[0] == wire
        && ints(last, "axes").as_deref() == Some(&[2, 3])
        && int(last, "keepdims") == Some(0);
    Ok(mean.then_some(out))
}

/// The plan and the pixel order when `proto` (read from `file`) is such a backbone for `views` × 3 × `h` × `w` images
/// (its input is then [views · h · w / 4, 12]: each row one 2×2 patch of pixels, RGB), else `None`.
pub fn plan(proto: &pb::ModelProto, file: &Path, views: usize, h: usize, w: usize) -> Result<Option<(TypedModel, Order)>> {
    let Some(layers) = layers(proto, file)? else { return Ok(None) };
    let levels = layers.len() as u32;
    if levels > 15 || h % (1 << levels) != 0 || w % (1 << levels) != 0 {
        return Ok(None);
    }
    let typed = products(&layers, views, h, w).with_context(|| format!("{}: planning the backbone as products", file.display()))?;
    Ok(Some((typed, Order::new(h, w, levels))))
}

fn products(layers: &[Layer], views: usize, h: usize, w: usize) -> Result<TypedModel> {
    let mut m = TypedModel::default();
    let mut rows = views * h * w / 4;
    let mut x = m.add_source("images", f32::fact([rows, 12]))?;
    for (i, l) in layers.iter().enumerate() {
        let (k, n) = (l.weight.shape()[0], l.weight.shape()[1]);
        if i > 0 {
            // four consecutive rows of C_in are one patch of 4 · C_in: no data moves
            let from = tvec![(rows).to_dim(), (k / 4).to_dim()];
            rows /= 4;
            x = m.wire_node(format!("{}.patches", l.name), AxisOp::Reshape(0, from, tvec![rows.to_dim(), k.to_dim()]), &[x])?[0];
        }
        let weight = m.add_const(format!("{}.weight", l.name), l.weight.clone())?;
        x = m.wire_node(&l.name, EinSum::new("mk,kn->mn".parse()?, f32::datum_type()), &[x, weight])?[0];
        let bias = m.add_const(format!("{}.bias", l.name), l.bias.clone())?;
        x = m.wire_node(format!("{}.add", l.name), math::add(), &[x, bias])?[0];
        let zero = m.add_const(format!("{}.zero", l.name), tensor2(&[[0f32]]))?;
        x = m.wire_node(format!("{}.relu", l.name), math::max(), &[x, zero])?[0];
        ensure!(m.outlet_fact(x)?.shape.as_concrete() == Some(&[rows, n][..]), "layer {} computes {:?}", l.name, m.outlet_fact(x)?.shape);
    }
    // [views · P, C] -> [views, P, C] -> mean over P -> [views, C]
    let c = layers.last().map(|l| l.weight.shape()[1]).unwrap_or(3);
    if rows % views != 0 {
        bail!("{rows} positions for {views} views");
    }
    x = m.wire_node("mean.views", AxisOp::Reshape(0, tvec![rows.to_dim()], tvec![views.to_dim(), (rows / views).to_dim()]), &[x])?[0];
    x = m.wire_node("mean", Reduce::new(tvec![1], Reducer::Mean), &[x])?[0];
    x = m.wire_node("features", AxisOp::Rm(1), &[x])?[0];
    ensure!(m.outlet_fact(x)?.shape.as_concrete() == Some(&[views, c][..]), "the mean computes {:?}", m.outlet_fact(x)?.shape);
    m.select_output_outlets(&[x])?;
    m.set_outlet_label(x, "features".to_string())?;
    let mut m = m.into_decluttered()?;
    m.optimize()?;
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::Order;

    #[test]
    fn the_order_puts_every_patch_in_four_consecutive_rows_at_every_level() {
        let (h, w, levels) = (16, 8, 3);
        let o = Order::new(h, w, levels);
        let mut seen = o.rows.clone();
        seen.sort();
        assert!(seen.iter().enumerate().all(|(i, &r)| r as usize == i), "not a permutation");
        for l in 0..levels {
            // after l layers a position covers a 2^l square; its row is the pixel's row >> 2l
            let s = 1 << l;
            for y in 0..h {
                for x in 0..w {
                    let pos = o.rows[y * w + x] >> (2 * l);
                    let (py, px) = (y / s, x / s);
                    assert_eq!(pos & 3, ((py & 1) << 1 | (px & 1)) as u32, "level {l}: ({y}, {x}) is not at (dy, dx) of its patch");
                    let corner = o.rows[(py & !1) * s * w + (px & !1) * s] >> (2 * l);
                    assert_eq!(pos >> 2, corner >> 2, "level {l}: ({y}, {x}) and its patch's corner are in different patches");
                }
            }
        }
        // the positions left after all levels are the blocks, row-major
        assert_eq!(o.rows[(h - 1) * w + w - 1] >> (2 * levels), ((h >> levels) * (w >> levels) - 1) as u32);
    }
}
