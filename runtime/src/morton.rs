//! The backbone planned as plain matrix products, without Im2col and without transposing a tensor.
//!
//! A backbone of L non-overlapping 2×2 stride-2 convolutions, each followed by a ReLU, and then a mean over the
//! image (the shipped `--cnn patch` backbone) gathers no pixels once its input is laid out channel-major, [channel,
//! pixel], with the pixels in an order whose most significant base-4 digit is the pixel's place (dy, dx) in its
//! first layer's 2×2 patch, the next digit its place in the second layer's patch, and so on; the lowest part names
//! the view and the block of 2^L × 2^L that is left after the last layer. A layer is then one product of its
//! weights [C_out, C_in · 4] by its input [C_in · 4, positions] into [C_out, positions], and the next layer's input
//! is that output read as [C_out · 4, positions / 4]: a reshape that moves no data, as the output's highest digit
//! is the next patch place. Each product's changing operand is position-contiguous, which tract packs by copying
//! runs (`pack_mn_major`); a position-major layout (the eleventh session's Morton rows) made it transpose every
//! input (`pack_k_major`, 19 % of the call). tract plans the ONNX convolutions as Im2col plus a product per layer,
//! and its Im2col, which gathers the patches of an NCHW image, was 37 % of the call (`runtime profile --graph
//! backbone`).
//!
//! The ONNX file and the contract are unchanged. Preprocessing writes the order (`Order`); the peers run the file.

use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math;

/// The input's pixel order, as preprocessing reads it: column c of the input [3, columns] is the pixel that starts
/// at byte `sources[c]` of the frame set [view, H, W, RGB]. Written column after column, the input is filled in
/// order; scattered pixel by pixel, nearby pixels land a quarter of the columns apart and every store missed the
/// cache (0.10-0.12 ms a frame set, against 0.04).
pub struct Order {
    pub sources: Vec<u32>,
}

impl Order {
    /// For `views` views of `h` × `w` and `levels` layers: a column is, from its most significant base-4 digit down,
    /// the pixel's place 2 · dy + dx in its patch at level 0, 1, …, levels − 1, then view · blocks + block (the
    /// block of 2^levels × 2^levels, row-major). After l layers a position's column is the pixel's column modulo
    /// (all columns) / 4^l, and its digit above that is its place in the next patch.
    pub fn new(views: usize, h: usize, w: usize, levels: u32) -> Order {
        let side = 1usize << levels;
        assert!(h % side == 0 && w % side == 0, "{h}x{w} is not made of {side}x{side} blocks");
        let blocks = (h >> levels) * (w >> levels);
        let low = views * blocks;
        let mut rows = vec![0u32; h * w];
        for y in 0..h {
            for x in 0..w {
                let mut high = 0usize;
                for l in 0..levels {
                    high = high * 4 + (((y >> l) & 1) << 1 | ((x >> l) & 1));
                }
                let block = (y >> levels) * (w >> levels) + (x >> levels);
                rows[y * w + x] = (high * low + block) as u32;
            }
        }
        // pixel (y, x) of view v is column rows[y · w + x] + v · blocks
        let mut sources = vec![0u32; views * h * w];
        for v in 0..views {
            for (pixel, &row) in rows.iter().enumerate() {
                sources[row as usize + v * blocks] = (3 * (v * h * w + pixel)) as u32;
            }
        }
        Order { sources }
    }
}

/// One convolution as a product: weights [C_out, C_in · 4] (columns ordered by the input channel, then dy, dx: the
/// ONNX weight [C_out, C_in, dy, dx] as it is stored) and biases [C_out, 1].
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
        let weight = w.into_shape(&[cout, cin * 4])?;
        let bias = b.into_shape(&[cout, 1])?;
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
/// (its input is then [12, views · h · w / 4]: the image [3, views · h · w] in `Order`'s columns), else `None`.
pub fn plan(proto: &pb::ModelProto, file: &Path, views: usize, h: usize, w: usize) -> Result<Option<(TypedModel, Order)>> {
    let Some(layers) = layers(proto, file)? else { return Ok(None) };
    let levels = layers.len() as u32;
    if levels > 15 || h % (1 << levels) != 0 || w % (1 << levels) != 0 {
        return Ok(None);
    }
    let typed = products(&layers, views, h, w).with_context(|| format!("{}: planning the backbone as products", file.display()))?;
    Ok(Some((typed, Order::new(views, h, w, levels))))
}

fn products(layers: &[Layer], views: usize, h: usize, w: usize) -> Result<TypedModel> {
    let mut m = TypedModel::default();
    let mut cols = views * h * w / 4;
    let mut x = m.add_source("images", f32::fact([12, cols]))?;
    for (i, l) in layers.iter().enumerate() {
        let (n, k) = (l.weight.shape()[0], l.weight.shape()[1]);
        if i > 0 {
            // the output's highest digit is the next patch place: [C_in, cols] is [C_in · 4, cols / 4], no data moves
            let from = tvec![(k / 4).to_dim(), cols.to_dim()];
            cols /= 4;
            x = m.wire_node(format!("{}.patches", l.name), AxisOp::Reshape(0, from, tvec![k.to_dim(), cols.to_dim()]), &[x])?[0];
        }
        let weight = m.add_const(format!("{}.weight", l.name), l.weight.clone())?;
        x = m.wire_node(&l.name, EinSum::new("mk,kn->mn".parse()?, f32::datum_type()), &[weight, x])?[0];
        let bias = m.add_const(format!("{}.bias", l.name), l.bias.clone())?;
        x = m.wire_node(format!("{}.add", l.name), math::add(), &[x, bias])?[0];
        let zero = m.add_const(format!("{}.zero", l.name), tensor2(&[[0f32]]))?;
        x = m.wire_node(format!("{}.relu", l.name), math::max(), &[x, zero])?[0];
        ensure!(m.outlet_fact(x)?.shape.as_concrete() == Some(&[n, cols][..]), "layer {} computes {:?}", l.name, m.outlet_fact(x)?.shape);
    }
    // the mean over each view's blocks, as a product by [views, views · blocks] (1 / blocks where the column is the
    // view's): [views, C] comes out as the contract has it, with no transpose (a Reduce and a move took 4 % of the call)
    let c = layers.last().map(|l| l.weight.shape()[0]).unwrap_or(3);
    if cols % views != 0 {
        bail!("{cols} positions for {views} views");
    }
    let blocks = cols / views;
    let mean = tract_ndarray::Array2::from_shape_fn((views, cols), |(v, j)| if j / blocks == v { 1.0 / blocks as f32 } else { 0.0 });
    let mean = m.add_const("mean.weights", mean.into_tensor())?;
    x = m.wire_node("features", EinSum::new("vj,cj->vc".parse()?, f32::datum_type()), &[mean, x])?[0];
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
    fn each_level_s_patch_place_is_the_highest_digit_of_what_is_left() {
        let (views, h, w, levels) = (3, 16, 8, 3);
        let o = Order::new(views, h, w, levels);
        let total = views * h * w;
        // the column of each pixel, from the order's sources; every pixel has exactly one
        let mut column = vec![usize::MAX; total];
        for (c, &at) in o.sources.iter().enumerate() {
            assert_eq!(at % 3, 0, "column {c} does not start at a pixel");
            assert_eq!(column[at as usize / 3], usize::MAX, "two columns read pixel {}", at / 3);
            column[at as usize / 3] = c;
        }
        assert!(o.sources.len() == total && column.iter().all(|&c| c < total), "not a permutation of the columns");
        let col = |v: usize, y: usize, x: usize| column[v * h * w + y * w + x];
        let blocks = (h >> levels) * (w >> levels);
        for v in 0..views {
            for y in 0..h {
                for x in 0..w {
                    let c = col(v, y, x);
                    for l in 0..levels as usize {
                        // before layer l the columns left are total / 4^l; the highest digit is the place in the patch
                        let left = total >> (2 * l);
                        let (place, rest) = ((c % left) / (left / 4), c % (left / 4));
                        let (py, px) = (y >> l, x >> l);
                        assert_eq!(place, (py & 1) << 1 | (px & 1), "level {l}: ({v}, {y}, {x}) is not at (dy, dx) of its patch");
                        // the four pixels (or positions) of a patch have the same rest: they become one position
                        let (cy, cx) = ((py & !1) << l, (px & !1) << l);
                        assert_eq!(rest, col(v, cy, cx) % (left / 4), "level {l}: ({v}, {y}, {x}) and its patch's corner part");
                    }
                    // what is left after every layer: the view, then its block
                    let block = (y >> levels) * (w >> levels) + (x >> levels);
                    assert_eq!(c % (total >> (2 * levels)), v * blocks + block);
                }
            }
        }
    }
}
