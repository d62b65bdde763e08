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
//! The first layers are computed while the pixels are read (`Stem`), those whose input has at most 32 channels (the
//! shipped backbone's first three). As a product the first (k = 12: 2×2 pixels × RGB) was tract's slowest per
//! multiply (38 GFLOP/s against 72-80 for the others), and its input, twelve floats a position written by
//! preprocessing and packed again by tract, was the largest tensor of the call. Then the second (k = 64) was: 29
//! GMAC/s against 37-42 for the rest, its input packed again; the stem runs such short sums at about 60
//! (runtime/PERFORMANCE.md, "Twenty-third session").
//!
//! The ONNX file and the contract are unchanged. Preprocessing reads the order and runs the stem's layers; the peers
//! run the file.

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
#[derive(Clone)]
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

/// The pixels read in `Order` and the backbone's first layers computed as they are read, block by block: the last
/// stem layer's output [C, positions] (row-major) is the input of the products that follow, as that layer's
/// product's output was. The earlier layers' outputs for a block live in registers and a few KiB of stack, never in
/// the plan's memory. A layer's output position p reads its input layer's positions d · P + p, d the place in the
/// patch and P the layer's own count of positions (the order's digits); the first layer reads pixels.
#[derive(Clone)]
pub struct Stem {
    pub order: Order,
    /// layers[0] reads the pixels, each next one its predecessor's output
    layers: Vec<Dense>,
    /// Whether the first block's pixels (pixel 0, which has no byte before it, among them) can be gathered from their
    /// own first byte: none is the frame set's last pixel. Otherwise that block is computed one position at a time.
    forward_first: bool,
}

/// A stem layer: weights [C_out, C_in · 4] (input channel, then the place 2 · dy + dx in the patch, as the ONNX weight
/// is stored; for the first layer the input channels are R, G, B) and biases [C_out].
#[derive(Clone)]
struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// f32 in one vector register (AVX2), and the positions computed together: V registers' worth (each broadcast
/// weight feeds V multiply-adds).
const LANES: usize = 8;
const V: usize = 2;
const BLOCK: usize = V * LANES;
/// The stem takes the layers after the first while their input has at most MAX_CIN channels (a block's input is
/// 4 · C_in · V registers of stack) and their output at most MAX_COUT (the one-at-a-time path's arrays); tract
/// plans the rest, whose longer sums its kernels run well.
const MAX_CIN: usize = 32;
const MAX_COUT: usize = 64;
/// The output channels accumulated together (V registers each).
const GROUP: usize = 4;

/// Pixel normalisation per channel, x = byte · a + b (the manifest's (byte · scale − mean) / std).
pub type Affine = [(f32, f32); 3];

impl Stem {
    fn new(order: Order, layers: Vec<Dense>) -> Stem {
        let mut stem = Stem { order, layers, forward_first: false };
        let (cols, bytes) = (stem.positions(0), 3 * stem.order.sources.len());
        stem.forward_first = (0..4).all(|d| (0..BLOCK.min(cols)).all(|p| stem.order.sources[d * cols + p] as usize + 4 <= bytes));
        stem
    }

    /// Output positions of layer `l`
    fn positions(&self, l: usize) -> usize {
        self.order.sources.len() >> (2 * (l + 1))
    }

    /// `frames`: the frame set [view, H, W, RGB] the order was made for; `norm`: each channel's normalisation;
    /// `out`: [C, positions] of the last stem layer. The normalisation is folded into the first layer's weights (W ·
    /// (a · byte + b) = (W · a) · byte + W · b), so a pixel's bytes enter the products as they are.
    pub fn run(&self, frames: &[u8], norm: &Affine, out: &mut [f32]) {
        let top = self.layers.len() - 1;
        let q = self.positions(top);
        assert_eq!(frames.len(), self.order.sources.len() * 3, "the stem reads {} pixels", self.order.sources.len());
        assert_eq!(out.len(), self.layers[top].bias.len() * q, "the stem writes [{}, {q}]", self.layers[top].bias.len());
        let c1 = self.layers[0].bias.len();
        let mut weight = [0f32; 12 * MAX_COUT];
        let mut bias = [0f32; MAX_COUT];
        for c in 0..c1 {
            bias[c] = self.layers[0].bias[c];
            for k in 0..12 {
                let (a, b) = norm[k / 4];
                weight[c * 12 + k] = self.layers[0].weight[c * 12 + k] * a;
                bias[c] += self.layers[0].weight[c * 12 + k] * b;
            }
        }
        let first = (&weight[..12 * c1], &bias[..c1]);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the functions are compiled for (checked just above).
            unsafe {
                let from = if self.forward_first { 0 } else { BLOCK.min(q) };
                self.portable_fma(frames, first, out, 0..from);
                let full = q / BLOCK * BLOCK;
                for p0 in (from..full).step_by(BLOCK) {
                    self.block(top, p0, frames, first, out[p0..].as_mut_ptr(), q);
                }
                self.portable_fma(frames, first, out, full.max(from)..q);
            }
            return;
        }
        self.portable::<false>(frames, first, out, 0..q)
    }

    /// `portable` with fused multiply-adds, as `block` rounds: a view's features do not depend on which slot of the
    /// frame set it came in.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn portable_fma(&self, frames: &[u8], first: (&[f32], &[f32]), out: &mut [f32], range: std::ops::Range<usize>) {
        self.portable::<true>(frames, first, out, range)
    }

    /// The last layer's positions in `range` one at a time (a CPU without AVX2 and FMA; with them, the ends that are
    /// not a whole block), in `block`'s order of operations.
    #[inline(always)]
    fn portable<const FUSED: bool>(&self, frames: &[u8], first: (&[f32], &[f32]), out: &mut [f32], range: std::ops::Range<usize>) {
        let top = self.layers.len() - 1;
        let q = self.positions(top);
        let mut y = [0f32; MAX_COUT];
        for p in range {
            self.at::<FUSED>(top, p, frames, first, &mut y);
            for (c, y) in y[..self.layers[top].bias.len()].iter().enumerate() {
                out[c * q + p] = *y;
            }
        }
    }

    /// Layer `l`'s outputs at position `p` into `y`.
    #[inline(always)]
    fn at<const FUSED: bool>(&self, l: usize, p: usize, frames: &[u8], (weight1, bias1): (&[f32], &[f32]), y: &mut [f32; MAX_COUT]) {
        let mut x = [0f32; 4 * MAX_CIN];
        let (weight, bias) = if l == 0 {
            let cols = self.positions(0);
            for d in 0..4 {
                let at = self.order.sources[d * cols + p] as usize;
                for ch in 0..3 {
                    x[ch * 4 + d] = frames[at + ch] as f32;
                }
            }
            (weight1, bias1)
        } else {
            let (cin, pl) = (self.layers[l - 1].bias.len(), self.positions(l));
            let mut below = [0f32; MAX_COUT];
            for d in 0..4 {
                self.at::<FUSED>(l - 1, d * pl + p, frames, (weight1, bias1), &mut below);
                for c in 0..cin {
                    x[c * 4 + d] = below[c];
                }
            }
            (&self.layers[l].weight[..], &self.layers[l].bias[..])
        };
        let k = weight.len() / bias.len();
        for (c, y) in y[..bias.len()].iter_mut().enumerate() {
            let w = &weight[c * k..(c + 1) * k];
            *y = w.iter().zip(&x[..k]).fold(bias[c], |a, (w, x)| if FUSED { w.mul_add(*x, a) } else { w * x + a }).max(0.0);
        }
    }

    /// Layer `l`'s outputs at BLOCK positions from `p0`, channel c's stored at `dst + c · stride`. The first layer
    /// gathers per patch place one vector of the four bytes around each position's pixel and splits them into three
    /// vectors of f32; a later one computes its input layer's four blocks (one per patch place) onto the stack. Then
    /// `dense`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block(&self, l: usize, p0: usize, frames: &[u8], first: (&[f32], &[f32]), dst: *mut f32, stride: usize) {
        use std::arch::x86_64::*;
        use std::mem::MaybeUninit;
        let zero = _mm256_setzero_ps();
        if l == 0 {
            let cols = self.positions(0);
            // The word gathered per pixel: from the byte before it (R, G, B in its upper three bytes) or, in the block
            // that holds pixel 0, from its own first byte (R, G, B in the lower three).
            let back = (p0 > 0) as i32;
            let (shift_r, shift_g, shift_b) = (_mm_cvtsi32_si128(8 * back), _mm_cvtsi32_si128(8 + 8 * back), _mm_cvtsi32_si128(16 + 8 * back));
            let (from, byte) = (_mm256_set1_epi32(back), _mm256_set1_epi32(0xff));
            let mut x = [[zero; V]; 12];
            for d in 0..4 {
                for v in 0..V {
                    let at = &self.order.sources[d * cols + p0 + v * LANES..][..LANES];
                    // SAFETY: `at` holds LANES u32 and every source s is a pixel's first byte; past position 0, s ≥ 1
                    // (only column 0 reads byte 0) and s + 3 ≤ frames.len() (asserted in run), so bytes s − 1 .. s + 3
                    // are in `frames`; at 0, s + 4 ≤ frames.len() (forward_first, else run does not get here).
                    let word = unsafe {
                        let idx = _mm256_sub_epi32(_mm256_loadu_si256(at.as_ptr() as *const __m256i), from);
                        _mm256_i32gather_epi32::<1>(frames.as_ptr() as *const i32, idx)
                    };
                    x[d][v] = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srl_epi32(word, shift_r), byte));
                    x[4 + d][v] = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srl_epi32(word, shift_g), byte));
                    x[8 + d][v] = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srl_epi32(word, shift_b), byte));
                }
            }
            // SAFETY: the caller's
            unsafe { dense(&x, first.0, first.1, dst, stride) };
            return;
        }
        let (cin, pl) = (self.layers[l - 1].bias.len(), self.positions(l));
        // x[c · 4 + d]: input channel c at place d, BLOCK f32 each; every one of the 4 · cin is written before it is read
        let mut x = [MaybeUninit::<[__m256; V]>::uninit(); 4 * MAX_CIN];
        for d in 0..4 {
            // SAFETY: channel c's vectors land in x[c · 4 + d], c < cin ≤ MAX_CIN
            unsafe { self.block(l - 1, d * pl + p0, frames, first, (x.as_mut_ptr().add(d)) as *mut f32, 4 * BLOCK) };
        }
        // SAFETY: the four blocks wrote x[..4 · cin]; then the caller's
        unsafe {
            let x = std::slice::from_raw_parts(x.as_ptr() as *const [__m256; V], 4 * cin);
            dense(x, &self.layers[l].weight, &self.layers[l].bias, dst, stride)
        };
    }
}

/// A dense layer with its ReLU at BLOCK positions, GROUP output channels (fewer at the end) at once: each input vector
/// loaded once and multiplied by GROUP broadcast weights, so that 2 · GROUP accumulators hide the multiply-adds'
/// latency. `x`: the inputs [k][V]; `weight`: [C_out, k]; channel c's BLOCK outputs are stored at `dst + c · stride`
/// (the caller vouches for the memory). The sums run as `Stem::at` runs them: bias, then k in order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dense(x: &[[std::arch::x86_64::__m256; V]], weight: &[f32], bias: &[f32], dst: *mut f32, stride: usize) {
    let mut c = 0;
    while c < bias.len() {
        // SAFETY: the caller's
        c += unsafe {
            if c + GROUP <= bias.len() {
                dense_group::<GROUP>(x, weight, bias, c, dst, stride);
                GROUP
            } else {
                dense_group::<1>(x, weight, bias, c, dst, stride);
                1
            }
        };
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dense_group<const G: usize>(x: &[[std::arch::x86_64::__m256; V]], weight: &[f32], bias: &[f32], c0: usize, dst: *mut f32, stride: usize) {
    use std::arch::x86_64::*;
    let k = x.len();
    let w = &weight[c0 * k..(c0 + G) * k];
    let mut acc: [[__m256; V]; G] = std::array::from_fn(|g| [_mm256_set1_ps(bias[c0 + g]); V]);
    for (i, xi) in x.iter().enumerate() {
        for g in 0..G {
            // SAFETY: g · k + i < G · k = w.len()
            let wi = unsafe { _mm256_broadcast_ss(w.get_unchecked(g * k + i)) };
            for v in 0..V {
                acc[g][v] = _mm256_fmadd_ps(wi, xi[v], acc[g][v]);
            }
        }
    }
    for (g, a) in acc.iter().enumerate() {
        for (v, a) in a.iter().enumerate() {
            // SAFETY: the caller's
            unsafe { _mm256_storeu_ps(dst.add((c0 + g) * stride + v * LANES), _mm256_max_ps(*a, _mm256_setzero_ps())) };
        }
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
/// plan's input is then the stem's output, [C_out of its last layer, views · h · w / 4^layers], in the shape the
/// plan's source declares), else `None`.
pub fn plan(proto: &pb::ModelProto, file: &Path, views: usize, h: usize, w: usize) -> Result<Option<(TypedModel, Stem)>> {
    let Some(layers) = layers(proto, file)? else { return Ok(None) };
    let levels = layers.len() as u32;
    if levels == 0 || levels > 15 || h % (1 << levels) != 0 || w % (1 << levels) != 0 || layers[0].weight.shape()[0] > MAX_COUT {
        return Ok(None);
    }
    let fits = |l: &Layer| l.weight.shape()[1] / 4 <= MAX_CIN && l.weight.shape()[0] <= MAX_COUT;
    let n = 1 + layers[1..].iter().take_while(|l| fits(l)).count();
    let cout = layers[n - 1].weight.shape()[0];
    let q = (views * h * w) >> (2 * n);
    let typed = products(&layers[n..], cout, q, views).with_context(|| format!("{}: planning the backbone as products", file.display()))?;
    let order = Order::new(views, h, w, levels);
    // `block` reads the byte before each pixel past position 0: only the first frame's first pixel has none, and it
    // must be column 0
    ensure!(order.sources.iter().position(|&s| s == 0) == Some(0), "the order does not start at the first pixel");
    let plain = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()) };
    let dense = layers[..n].iter().map(|l| Ok(Dense { weight: plain(&l.weight)?, bias: plain(&l.bias)? })).collect::<Result<Vec<_>>>()?;
    let stem = Stem::new(order, dense);
    Ok(Some((typed, stem)))
}

/// The layers after the stem's, from its output [`channels`, `cols`], and the mean over each view. The source is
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
    use super::{Affine, Dense, Order, Stem};

    /// The stem against its layers computed from pixel coordinates in f64: view v's output at a last-layer patch
    /// (py, px) sits at the column the order gives the patch's corner pixel (its place digits 0), for every channel;
    /// and every position as the one-at-a-time path computes it, to the bit (a view's features do not depend on its
    /// slot in the frame set).
    #[test]
    fn the_stem_is_its_convolutions_at_each_patch_s_column() {
        // 16 x 32 views, three layers: 32 positions, so the vector path runs two blocks; channel counts that leave a
        // group's remainder
        let (views, h, w, levels) = (4, 16, 32, 4);
        let channels = [3, 5, 11, 6];
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as u32
        };
        let frames: Vec<u8> = (0..views * h * w * 3).map(|_| (next() % 256) as u8).collect();
        let mut uniform = |n: usize, scale: f32| -> Vec<f32> { (0..n).map(|_| ((next() % 2001) as f32 / 1000.0 - 1.0) * scale).collect() };
        let layers: Vec<Dense> = channels.windows(2).map(|c| Dense { weight: uniform(c[1] * c[0] * 4, 0.6), bias: uniform(c[1], 0.5) }).collect();
        let stem = Stem::new(Order::new(views, h, w, levels), layers.clone());
        assert!(stem.forward_first, "the first block does not hold the last pixel here");
        let norm = [(1.0 / 57.0, -0.4), (1.0 / 60.0, -0.5), (1.0 / 58.0, -0.45)];
        let n = layers.len();
        let q = (views * h * w) >> (2 * n);
        let mut out = vec![f32::NAN; channels[n] * q];
        stem.run(&frames, &norm, &mut out);
        // layer l's outputs for the patch of side 2^(l + 1) at pixel (y, x) of view v, in f64
        fn reference(l: usize, v: usize, y: usize, x: usize, layers: &[Dense], frames: &[u8], norm: &Affine, hw: (usize, usize)) -> Vec<f64> {
            let half = 1 << l;
            let mut input = Vec::new();
            for (d, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                let (yy, xx) = (y + dy * half, x + dx * half);
                let below: Vec<f64> = if l == 0 {
                    (0..3).map(|ch| frames[3 * (v * hw.0 * hw.1 + yy * hw.1 + xx) + ch] as f64 * norm[ch].0 as f64 + norm[ch].1 as f64).collect()
                } else {
                    reference(l - 1, v, yy, xx, layers, frames, norm, hw)
                };
                input.push((d, below));
            }
            let cin = input[0].1.len();
            let layer = &layers[l];
            (0..layer.bias.len())
                .map(|c| {
                    let mut a = layer.bias[c] as f64;
                    for (d, below) in &input {
                        for (ci, b) in below.iter().enumerate() {
                            a += layer.weight[c * cin * 4 + ci * 4 + d] as f64 * b;
                        }
                    }
                    a.max(0.0)
                })
                .collect()
        }
        let column = |v: usize, y: usize, x: usize| {
            let at = (3 * (v * h * w + y * w + x)) as u32;
            stem.order.sources.iter().position(|&s| s == at).unwrap()
        };
        let side = 1 << n;
        let mut positive = 0;
        for v in 0..views {
            for py in 0..h / side {
                for px in 0..w / side {
                    let j = column(v, side * py, side * px);
                    assert!(j < q, "the corner of patch ({py}, {px}) is not at places 0");
                    let want = reference(n - 1, v, side * py, side * px, &layers, &frames, &norm, (h, w));
                    for (c, want) in want.iter().enumerate() {
                        let got = out[c * q + j] as f64;
                        positive += (*want > 0.1) as usize;
                        assert!((got - want).abs() < 1e-4, "view {v} patch ({py}, {px}) channel {c}: {got} against {want}");
                    }
                }
            }
        }
        assert!(positive > channels[n] * q / 4, "too few outputs above the ReLU ({positive}) to test anything");
        let (mut wf, mut bf) = (vec![0f32; channels[1] * 12], layers[0].bias.clone());
        for c in 0..channels[1] {
            for k in 0..12 {
                wf[c * 12 + k] = layers[0].weight[c * 12 + k] * norm[k / 4].0;
                bf[c] += layers[0].weight[c * 12 + k] * norm[k / 4].1;
            }
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            let mut one = vec![f32::NAN; out.len()];
            // SAFETY: the CPU has the features (checked above)
            unsafe { stem.portable_fma(&frames, (&wf, &bf), &mut one, 0..q) };
            assert!(one.iter().zip(&out).all(|(a, b)| a.to_bits() == b.to_bits()), "the vector path rounds otherwise than one at a time");
            // the first block one at a time, as when it holds the frame set's last pixel
            let backward = Stem { forward_first: false, ..stem.clone() };
            let mut other = vec![f32::NAN; out.len()];
            backward.run(&frames, &norm, &mut other);
            assert!(other.iter().zip(&out).all(|(a, b)| a.to_bits() == b.to_bits()), "the first block gathered forward differs");
        }
        // without vector instructions, every column as with them up to rounding
        let mut plain = vec![f32::NAN; out.len()];
        stem.portable::<false>(&frames, (&wf, &bf), &mut plain, 0..q);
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
