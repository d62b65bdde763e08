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
//! The first layer (k = 12: 2×2 pixels × RGB) is computed while the pixels are read (`Stem`): as a product it was
//! tract's slowest per multiply (38 GFLOP/s against 72-80 for the others), and its input, twelve floats a position
//! written by preprocessing and packed again by tract, was the largest tensor of the call.
//!
//! The ONNX file and the contract are unchanged. Preprocessing reads the order and runs the first layer (`Stem`);
//! the peers run the file.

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

/// The pixels read in `Order` and the first layer computed as they are read: its output [C_out, columns / 4]
/// (row-major) is the input of the products that follow, as the first product's output was.
pub struct Stem {
    pub order: Order,
    cout: usize,
    /// [C_out, 12]: input channel, then the patch place 2 · dy + dx, as the ONNX weight is stored
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// f32 in one vector register (AVX2), and the positions computed together: two registers' worth.
const LANES: usize = 8;
const BLOCK: usize = 2 * LANES;
/// The most output channels the stem computes (its folded weights live on the stack); a wider first layer is planned
/// as the file says.
const MAX_COUT: usize = 64;

/// Pixel normalisation per channel, x = byte · a + b (the manifest's (byte · scale − mean) / std).
pub type Affine = [(f32, f32); 3];

impl Stem {
    /// `frames`: the frame set [view, H, W, RGB] the order was made for; `norm`: each channel's normalisation;
    /// `out`: [C_out, columns / 4]. The normalisation is folded into the weights (W · (a · byte + b) = (W · a) ·
    /// byte + W · b), so a pixel's bytes enter the products as they are.
    pub fn run(&self, frames: &[u8], norm: &Affine, out: &mut [f32]) {
        let cols = self.order.sources.len() / 4;
        assert_eq!(frames.len(), self.order.sources.len() * 3, "the stem reads {} pixels", self.order.sources.len());
        assert_eq!(out.len(), self.cout * cols, "the stem writes [{}, {cols}]", self.cout);
        let mut weight = [0f32; 12 * MAX_COUT];
        let mut bias = [0f32; MAX_COUT];
        for c in 0..self.cout {
            bias[c] = self.bias[c];
            for k in 0..12 {
                let (a, b) = norm[k / 4];
                weight[c * 12 + k] = self.weight[c * 12 + k] * a;
                bias[c] += self.weight[c * 12 + k] * b;
            }
        }
        let (weight, bias) = (&weight[..12 * self.cout], &bias[..self.cout]);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the functions are compiled for (checked just above).
            unsafe {
                // Columns 0..BLOCK read pixel 0, which has no byte before it (see run_fma): one at a time.
                self.portable_fma(frames, weight, bias, out, 0..BLOCK.min(cols));
                let done = self.run_fma(frames, weight, bias, out);
                self.portable_fma(frames, weight, bias, out, done..cols);
            }
            return;
        }
        self.portable::<false>(frames, weight, bias, out, 0..cols)
    }

    /// `portable` with fused multiply-adds, as run_fma rounds: a view's features do not depend on which slot of the
    /// frame set it came in.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn portable_fma(&self, frames: &[u8], weight: &[f32], bias: &[f32], out: &mut [f32], range: std::ops::Range<usize>) {
        self.portable::<true>(frames, weight, bias, out, range)
    }

    /// The positions in `range` one at a time (a CPU without AVX2 and FMA; with them, the first and last few).
    #[inline(always)]
    fn portable<const FUSED: bool>(&self, frames: &[u8], weight: &[f32], bias: &[f32], out: &mut [f32], range: std::ops::Range<usize>) {
        let cols = self.order.sources.len() / 4;
        for j in range {
            let mut x = [0f32; 12];
            for d in 0..4 {
                let at = self.order.sources[d * cols + j] as usize;
                for ch in 0..3 {
                    x[ch * 4 + d] = frames[at + ch] as f32;
                }
            }
            for c in 0..self.cout {
                let w = &weight[c * 12..c * 12 + 12];
                let a = (0..12).fold(bias[c], |a, k| if FUSED { w[k].mul_add(x[k], a) } else { w[k] * x[k] + a });
                out[c * cols + j] = a.max(0.0);
            }
        }
    }

    /// Positions BLOCK at a time from BLOCK on: per patch place one gather per vector of the four bytes that end with
    /// each position's pixel (the byte before it, R, G, B), split into three vectors of f32; then per output channel
    /// 12 broadcast weights, each multiplied into both vectors (a broadcast is half as many instructions per FMA as
    /// with one vector), the ReLU and the stores into the channel's row. Returns where it stopped.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_fma(&self, frames: &[u8], weight: &[f32], bias: &[f32], out: &mut [f32]) -> usize {
        use std::arch::x86_64::*;
        let cols = self.order.sources.len() / 4;
        let full = cols / BLOCK * BLOCK;
        let (zero, one, byte) = (_mm256_setzero_ps(), _mm256_set1_epi32(1), _mm256_set1_epi32(0xff));
        let mut x = [[zero; BLOCK / LANES]; 12];
        for j0 in (BLOCK..full).step_by(BLOCK) {
            for d in 0..4 {
                for v in 0..BLOCK / LANES {
                    let at = &self.order.sources[d * cols + j0 + v * LANES..d * cols + j0 + (v + 1) * LANES];
                    // SAFETY: `at` holds LANES u32; every source s is a pixel's first byte with s ≥ 1 (only column 0
                    // reads byte 0) and s + 3 ≤ frames.len() (asserted in run), so bytes s − 1 .. s + 3 are in `frames`.
                    let word = unsafe {
                        let idx = _mm256_sub_epi32(_mm256_loadu_si256(at.as_ptr() as *const __m256i), one);
                        _mm256_i32gather_epi32::<1>(frames.as_ptr() as *const i32, idx)
                    };
                    x[d][v] = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<8>(word), byte));
                    x[4 + d][v] = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<16>(word), byte));
                    x[8 + d][v] = _mm256_cvtepi32_ps(_mm256_srli_epi32::<24>(word));
                }
            }
            for c in 0..self.cout {
                let w = &weight[c * 12..c * 12 + 12];
                let mut acc = [_mm256_set1_ps(bias[c]); BLOCK / LANES];
                for k in 0..12 {
                    let wk = _mm256_set1_ps(w[k]);
                    for v in 0..BLOCK / LANES {
                        acc[v] = _mm256_fmadd_ps(wk, x[k][v], acc[v]);
                    }
                }
                let dst = &mut out[c * cols + j0..c * cols + j0 + BLOCK];
                for v in 0..BLOCK / LANES {
                    // SAFETY: dst holds BLOCK f32
                    unsafe { _mm256_storeu_ps(dst.as_mut_ptr().add(v * LANES), _mm256_max_ps(acc[v], zero)) };
                }
            }
        }
        full.max(BLOCK.min(cols))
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

/// The plan and its stem when `proto` (read from `file`) is such a backbone for `views` × 3 × `h` × `w` images (the
/// plan's input is then the stem's output, [C_out of the first layer, views · h · w / 4], in the shape the plan's
/// source declares), else `None`.
pub fn plan(proto: &pb::ModelProto, file: &Path, views: usize, h: usize, w: usize) -> Result<Option<(TypedModel, Stem)>> {
    let Some(layers) = layers(proto, file)? else { return Ok(None) };
    let levels = layers.len() as u32;
    if levels == 0 || levels > 15 || h % (1 << levels) != 0 || w % (1 << levels) != 0 || layers[0].weight.shape()[0] > MAX_COUT {
        return Ok(None);
    }
    let (first, rest) = layers.split_first().expect("one layer at least");
    let cout = first.weight.shape()[0];
    let cols = views * h * w / 4;
    let typed = products(rest, cout, cols, views).with_context(|| format!("{}: planning the backbone as products", file.display()))?;
    let order = Order::new(views, h, w, levels);
    // run_fma reads the byte before each pixel: only the first frame's first pixel has none, and it must be column 0
    // (computed one at a time)
    ensure!(order.sources.iter().position(|&s| s == 0) == Some(0), "the order does not start at the first pixel");
    let stem = Stem {
        order,
        cout,
        weight: first.weight.try_as_plain_ram()?.as_slice::<f32>()?.to_vec(),
        bias: first.bias.try_as_plain_ram()?.as_slice::<f32>()?.to_vec(),
    };
    Ok(Some((typed, stem)))
}

/// The layers after the first, from its output [`channels`, `cols`], and the mean over each view. The source is
/// declared as the second layer's input, [`channels` · 4, `cols` / 4] (the same bytes): a reshape of a source made
/// tract copy it (the caller holds the input tensor).
fn products(layers: &[Layer], channels: usize, cols: usize, views: usize) -> Result<TypedModel> {
    let mut m = TypedModel::default();
    let mut cols = cols;
    let mut x = if layers.is_empty() {
        m.add_source("images", f32::fact([channels, cols]))?
    } else {
        cols /= 4;
        m.add_source("images", f32::fact([channels * 4, cols]))?
    };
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
    let c = layers.last().map(|l| l.weight.shape()[0]).unwrap_or(channels);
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
    use super::{Order, Stem};

    /// The stem against the first layer computed from pixel coordinates: view v's output at patch (py, px) sits at
    /// the column the order gives the patch's corner pixel (its place digit 0), for every channel.
    #[test]
    fn the_stem_is_the_first_convolution_at_each_patch_s_column() {
        let (views, h, w, levels) = (4, 16, 16, 2);
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as u32
        };
        let frames: Vec<u8> = (0..views * h * w * 3).map(|_| (next() % 256) as u8).collect();
        let cout = 5;
        let weight: Vec<f32> = (0..cout * 12).map(|_| (next() % 2001) as f32 / 1000.0 - 1.0).collect();
        let bias: Vec<f32> = (0..cout).map(|_| (next() % 201) as f32 / 100.0 - 1.0).collect();
        let stem = Stem { order: Order::new(views, h, w, levels), cout, weight: weight.clone(), bias: bias.clone() };
        let norm = [(1.0 / 57.0, -0.4), (1.0 / 60.0, -0.5), (1.0 / 58.0, -0.45)];
        let cols = views * h * w / 4;
        let mut out = vec![f32::NAN; cout * cols];
        stem.run(&frames, &norm, &mut out);
        let column = |v: usize, y: usize, x: usize| {
            let at = (3 * (v * h * w + y * w + x)) as u32;
            stem.order.sources.iter().position(|&s| s == at).unwrap()
        };
        for v in 0..views {
            for py in 0..h / 2 {
                for px in 0..w / 2 {
                    let j = column(v, 2 * py, 2 * px);
                    assert!(j < cols, "the corner of patch ({py}, {px}) is not at place 0");
                    for c in 0..cout {
                        let mut want = bias[c] as f64;
                        for ch in 0..3 {
                            for (d, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                                let byte = frames[3 * (v * h * w + (2 * py + dy) * w + 2 * px + dx) + ch] as f64;
                                let x = byte * norm[ch].0 as f64 + norm[ch].1 as f64;
                                want += weight[c * 12 + ch * 4 + d] as f64 * x;
                            }
                        }
                        let got = out[c * cols + j] as f64;
                        assert!((got - want.max(0.0)).abs() < 1e-4, "view {v} patch ({py}, {px}) channel {c}: {got} against {want}");
                    }
                }
            }
        }
        // without vector instructions, every column as with them up to rounding
        let (mut wf, mut bf) = (vec![0f32; cout * 12], bias.clone());
        for c in 0..cout {
            for k in 0..12 {
                wf[c * 12 + k] = weight[c * 12 + k] * norm[k / 4].0;
                bf[c] += weight[c * 12 + k] * norm[k / 4].1;
            }
        }
        let mut plain = vec![f32::NAN; cout * cols];
        stem.portable::<false>(&frames, &wf, &bf, &mut plain, 0..cols);
        assert!(plain.iter().zip(&out).all(|(a, b)| (a - b).abs() < 1e-4));
    }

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
