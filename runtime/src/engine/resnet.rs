//! The image encoder's forward pass ([`crate::vision::ResNetEncoder`]) on
//! channels-last `f32` buffers, for every decision that needs no gradient:
//! `arpc serve`, closed-loop evaluation (`arpc eval`, `--eval-every`) and
//! `arpc latency` ([`super::CpuEngine::encode`]). Training keeps burn's
//! encoder, whose autodiff gives the gradients.
//!
//! Through burn the encoder was most of an image policy's decision: its
//! convolutions ran at a few tens of GFLOP/s on 84 x 84 frames. Here the
//! stride-1 3 x 3 convolutions run by Winograd's F(2 x 2, 3 x 3) on the
//! maps of 6 x 6 and larger (the heatmap heads' convolutions, see
//! `engine/winograd.rs`), the others as one im2col product each, and each
//! GroupNorm (with the ReLU and the shortcut after it) is two passes over
//! its map, the frames in parallel.
//!
//! The same function as burn's encoder to float rounding: the sums run in
//! other orders (Winograd's transforms, the products' blocking, the
//! statistics in `f64`), which the tests bound against burn's forward.

use super::backprop::transposed;
use super::{Conv, Lin, gemm, mm, param, shape_error};
use crate::error::{Result, RuntimeError};
use crate::vision::{BasicBlock, Frame, ResNetEncoder};
use burn::nn::GroupNorm;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use gemm::Mat;
use rayon::prelude::*;

/// Frames encoded at a time: bounds the im2col buffers (a group's first
/// convolution reads 16 x 42 x 42 rows of 147 values, 16.6 MB) while
/// keeping the products tall enough to use both cores.
const GROUP_FRAMES: usize = 16;

/// The smallest map side on which a stride-1 3 x 3 convolution runs by
/// Winograd's algorithm: its 2 x 2 output tiles cover a 3 x 3 map with
/// 4 x 4, so the smallest maps lose most of its 2.25 times fewer
/// multiply-adds to the padding.
const WINOGRAD_SIDE: usize = 6;

/// A convolution of the encoder: `k x k`, stride `stride`, zero padding
/// `k / 2`, weights as the engine's im2col rows `[(dy, dx, cin), cout]`.
struct StridedConv {
    conv: Conv,
    /// The stride-1 3 x 3 convolution run by Winograd's algorithm, for
    /// maps of [`WINOGRAD_SIDE`] and larger.
    wino: Option<Conv>,
    /// The weights packed for the engine's kernels (where the CPU runs
    /// them), for the im2col product.
    packed: Option<gemm::Packed>,
    stride: usize,
}

impl StridedConv {
    fn new(c: &Conv2d, pack: bool) -> Result<Self> {
        let [cout, cin, kh, kw] = c.weight.val().dims();
        let pad = kh / 2;
        let padded = match c.padding {
            PaddingConfig2d::Explicit(t, l, b, r) => [t, l, b, r] == [pad; 4],
            PaddingConfig2d::Valid => kh == 1,
            PaddingConfig2d::Same => c.stride == [1, 1],
        };
        if kh != kw
            || kh % 2 == 0
            || c.stride[0] != c.stride[1]
            || c.stride[0] == 0
            || c.dilation != [1, 1]
            || c.groups != 1
            || !padded
        {
            return Err(RuntimeError::Unsupported(
                "the CPU engine's image encoder runs odd square convolutions padded by half \
                 their size, one stride for both sides"
                    .into(),
            ));
        }
        let raw = param(&c.weight)?;
        let b = c.bias.as_ref().map(param).transpose()?;
        let conv = Conv::from_raw(&raw, (cin, cout, kh), false, b.clone());
        let stride = c.stride[0];
        let wino = (stride == 1 && kh == 3)
            .then(|| Conv::from_raw(&raw, (cin, cout, kh), false, b).winograd())
            .filter(|w| w.wino.is_some())
            .map(|w| w.packed(pack));
        let packed = if pack {
            gemm::Packed::new(&conv.w, kh * kh * cin, cout)
        } else {
            None
        };
        Ok(StridedConv {
            conv,
            wino,
            packed,
            stride,
        })
    }

    /// The output side of an input side `len`.
    fn out_len(&self, len: usize) -> usize {
        let (k, s) = (self.conv.k, self.stride);
        (len + 2 * (k / 2)).saturating_sub(k) / s + 1
    }

    /// `[n, h, w, cin]` -> `[n, ho, wo, cout]` and `(ho, wo)`.
    fn forward(
        &self,
        x: &[f32],
        (n, h, w): (usize, usize, usize),
    ) -> Result<(Vec<f32>, usize, usize)> {
        let c = &self.conv;
        let (k, cin, cout, s) = (c.k, c.cin, c.cout, self.stride);
        if x.len() != n * h * w * cin || h == 0 || w == 0 {
            return Err(shape_error("image encoder (convolution)"));
        }
        if let Some(wino) = &self.wino
            && h.min(w) >= WINOGRAD_SIDE
        {
            return Ok((wino.forward(x, n, h, w)?, h, w));
        }
        let (ho, wo) = (self.out_len(h), self.out_len(w));
        let rows = n * ho * wo;
        let taps = k * k * cin;
        let cols;
        let lhs = if k == 1 && s == 1 {
            Mat::rows(x, rows, cin)
        } else {
            cols = im2col_strided(x, (n, h, w, cin), k, s, (ho, wo));
            Mat::rows(&cols, rows, taps)
        };
        let mut y = match &c.b {
            Some(b) => b.repeat(rows),
            None => vec![0.0; rows * cout],
        };
        let add = c.b.is_some();
        match &self.packed {
            Some(p) => {
                if !p.matmul(&mut y, cout, lhs, add) {
                    return Err(shape_error("image encoder (convolution)"));
                }
            }
            None => mm(
                "image encoder (convolution)",
                &mut y,
                cout,
                lhs,
                Mat::rows(&c.w, taps, cout),
                add,
            )?,
        }
        Ok((y, ho, wo))
    }
}

/// im2col of channels-last maps `[n, h, w, c]` for a `k x k` window of
/// stride `s`, zero padding `k / 2`, to the output `ho x wo`: `[n ho wo, k² c]`,
/// taps row-major over `(dy, dx)` as the engine's convolution weights.
fn im2col_strided(
    x: &[f32],
    (n, h, w, c): (usize, usize, usize, usize),
    k: usize,
    s: usize,
    (ho, wo): (usize, usize),
) -> Vec<f32> {
    let (map, row) = (h * w * c, k * k * c);
    let pad = k / 2;
    gemm::par_build(n * ho * wo * row, (ho * wo * row).max(1), |ni, f| {
        let Some(xn) = x.get(ni * map..(ni + 1) * map) else {
            return;
        };
        for oy in 0..ho {
            for ox in 0..wo {
                for dy in 0..k {
                    let iy = (oy * s + dy).checked_sub(pad).filter(|&v| v < h);
                    for dx in 0..k {
                        let ix = (ox * s + dx).checked_sub(pad).filter(|&v| v < w);
                        match (iy, ix) {
                            (Some(iy), Some(ix)) => {
                                let p = iy * w + ix;
                                f.slice(&xn[p * c..(p + 1) * c]);
                            }
                            _ => f.zeros(c),
                        }
                    }
                }
            }
        }
    })
}

/// A GroupNorm of `groups` groups over channels-last maps, with its affine
/// weights (ones and zeros without them).
struct Gn {
    groups: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    eps: f64,
}

impl Gn {
    fn new(g: &GroupNorm) -> Result<Self> {
        let c = g.num_channels;
        let vec_or = |p: &Option<burn::module::Param<burn::prelude::Tensor<1>>>, v: f32| {
            p.as_ref()
                .map(param)
                .transpose()
                .map(|o| o.unwrap_or_else(|| vec![v; c]))
        };
        let (gamma, beta) = (vec_or(&g.gamma, 1.0)?, vec_or(&g.beta, 0.0)?);
        if g.num_groups == 0
            || !c.is_multiple_of(g.num_groups)
            || gamma.len() != c
            || beta.len() != c
        {
            return Err(shape_error("image encoder (GroupNorm)"));
        }
        Ok(Gn {
            groups: g.num_groups,
            gamma,
            beta,
            eps: g.epsilon,
        })
    }

    /// One map's (`[hw, c]`) statistics per group: the mean and
    /// `1 / sqrt(var + eps)`, in `f64`, the mean first and then the squared
    /// deviations, as burn's `group_norm` takes them (biased variance).
    fn stats(&self, xm: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let c = self.gamma.len();
        let cg = c / self.groups;
        let per_group = (xm.len() / c * cg) as f64;
        let mut sums = vec![0.0f64; c];
        for px in xm.chunks_exact(c) {
            for (s, &v) in sums.iter_mut().zip(px) {
                *s += f64::from(v);
            }
        }
        let mean: Vec<f64> = sums
            .chunks_exact(cg)
            .map(|g| g.iter().sum::<f64>() / per_group)
            .collect();
        let mut sq = vec![0.0f64; c];
        for px in xm.chunks_exact(c) {
            for (ci, (s, &v)) in sq.iter_mut().zip(px).enumerate() {
                let d = f64::from(v) - mean[ci / cg];
                *s += d * d;
            }
        }
        let inv = sq
            .chunks_exact(cg)
            .map(|g| 1.0 / (g.iter().sum::<f64>() / per_group + self.eps).sqrt())
            .collect();
        (mean, inv)
    }

    /// Normalises each of the `n` maps of `x` (`[n, hw, c]`) in place, adds
    /// `shortcut` (the same shape) after the affine when given, then the
    /// ReLU with `relu`.
    fn apply(&self, x: &mut [f32], n: usize, shortcut: Option<&[f32]>, relu: bool) -> Result<()> {
        let c = self.gamma.len();
        if n == 0 || !x.len().is_multiple_of(n * c) || shortcut.is_some_and(|s| s.len() != x.len())
        {
            return Err(shape_error("image encoder (GroupNorm)"));
        }
        let map = x.len() / n;
        let cg = c / self.groups;
        x.par_chunks_mut(map).enumerate().for_each(|(ni, xm)| {
            let (mean, inv) = self.stats(xm);
            // y = x a + b per channel
            let (mut a, mut b) = (vec![0.0f32; c], vec![0.0f32; c]);
            for ci in 0..c {
                let g = ci / cg;
                let scale = inv[g] * f64::from(self.gamma[ci]);
                a[ci] = scale as f32;
                b[ci] = (f64::from(self.beta[ci]) - mean[g] * scale) as f32;
            }
            let sc = shortcut.map(|s| &s[ni * map..(ni + 1) * map]);
            for (pi, px) in xm.chunks_exact_mut(c).enumerate() {
                let add = sc.map(|s| &s[pi * c..(pi + 1) * c]);
                for ci in 0..c {
                    let mut v = px[ci] * a[ci] + b[ci];
                    if let Some(s) = add {
                        v += s[ci];
                    }
                    px[ci] = if relu { v.max(0.0) } else { v };
                }
            }
        });
        Ok(())
    }
}

/// A basic block: two 3 x 3 convolutions, the shortcut projected by a
/// strided 1 x 1 convolution where the shape changes.
struct Block {
    conv1: StridedConv,
    gn1: Gn,
    conv2: StridedConv,
    gn2: Gn,
    down: Option<(StridedConv, Gn)>,
}

impl Block {
    fn new(b: &BasicBlock, pack: bool) -> Result<Self> {
        let down = match (&b.downsample_conv, &b.downsample_bn) {
            (Some(c), Some(g)) => Some((StridedConv::new(c, pack)?, Gn::new(g)?)),
            (None, None) => None,
            _ => return Err(shape_error("image encoder (shortcut)")),
        };
        Ok(Block {
            conv1: StridedConv::new(&b.conv1, pack)?,
            gn1: Gn::new(&b.bn1)?,
            conv2: StridedConv::new(&b.conv2, pack)?,
            gn2: Gn::new(&b.bn2)?,
            down,
        })
    }

    fn forward(
        &self,
        x: &[f32],
        (n, h, w): (usize, usize, usize),
    ) -> Result<(Vec<f32>, usize, usize)> {
        let (mut y, ho, wo) = self.conv1.forward(x, (n, h, w))?;
        self.gn1.apply(&mut y, n, None, true)?;
        let (mut y, ho2, wo2) = self.conv2.forward(&y, (n, ho, wo))?;
        let shortcut = match &self.down {
            Some((c, g)) => {
                let (mut s, ..) = c.forward(x, (n, h, w))?;
                g.apply(&mut s, n, None, false)?;
                s
            }
            None => x.to_vec(),
        };
        if shortcut.len() != y.len() {
            return Err(shape_error("image encoder (shortcut)"));
        }
        self.gn2.apply(&mut y, n, Some(&shortcut), true)?;
        Ok((y, ho2, wo2))
    }
}

/// The encoder's weights, as the engine runs them.
pub(crate) struct EngineResNet {
    conv1: StridedConv,
    gn1: Gn,
    blocks: Vec<Block>,
    keypoints: StridedConv,
    fc: Lin,
    proj: Lin,
}

impl EngineResNet {
    /// From burn's encoder (its current weights); with `pack`, the
    /// products' weights packed where the engine's kernels run.
    pub(crate) fn new(e: &ResNetEncoder, pack: bool) -> Result<Self> {
        Ok(EngineResNet {
            conv1: StridedConv::new(&e.conv1, pack)?,
            gn1: Gn::new(&e.bn1)?,
            blocks: e
                .blocks
                .iter()
                .map(|b| Block::new(b, pack))
                .collect::<Result<_>>()?,
            keypoints: StridedConv::new(&e.keypoints, pack)?,
            fc: Lin::new(&e.fc, pack)?,
            proj: Lin::new(&e.proj, pack)?,
        })
    }

    /// The token width.
    pub(crate) fn dim(&self) -> usize {
        self.proj.dout
    }

    /// Frames `[N, H W 3]` (channels-last, values 0..255) -> tokens
    /// `[N, dim]`, as [`ResNetEncoder::forward`] computes them.
    pub(crate) fn forward(&self, frames: &[f32], n: usize, frame: Frame) -> Result<Vec<f32>> {
        let Frame {
            height,
            width,
            crop,
        } = frame;
        let size = height * width * 3;
        if frames.len() != n * size || crop == 0 || crop > height || crop > width {
            return Err(RuntimeError::Input(format!(
                "the image encoder reads frames of {height} x {width} x 3 cropped to {crop}, \
                 got {} values for {n} frames",
                frames.len()
            )));
        }
        let mut out = Vec::with_capacity(n * self.dim());
        for first in (0..n).step_by(GROUP_FRAMES) {
            let count = GROUP_FRAMES.min(n - first);
            out.extend(self.forward_group(
                &frames[first * size..(first + count) * size],
                count,
                frame,
            )?);
        }
        Ok(out)
    }

    fn forward_group(&self, frames: &[f32], n: usize, frame: Frame) -> Result<Vec<f32>> {
        let crop = frame.crop;
        let x = crop_scaled(frames, n, frame);
        let (mut x, h, w) = self.conv1.forward(&x, (n, crop, crop))?;
        self.gn1.apply(&mut x, n, None, true)?;
        let (mut x, mut h, mut w) = max_pool3(&x, (n, h, w, self.conv1.conv.cout));
        for b in &self.blocks {
            (x, h, w) = b.forward(&x, (n, h, w))?;
        }
        let (kp, ..) = self.keypoints.forward(&x, (n, h, w))?; // [n, h w, K]
        let (coords, _) = spatial_softmax(&kp, n, (h, w), self.keypoints.conv.cout);
        let feat = self.fc.forward(&coords, n)?;
        self.proj.forward(&feat, n)
    }
}

/// A 3 x 3 max pool of stride 2, padding 1 (padded taps never win), over
/// channels-last maps `[n, h, w, c]`: the maps and their side lengths.
fn max_pool3(x: &[f32], (n, h, w, c): (usize, usize, usize, usize)) -> (Vec<f32>, usize, usize) {
    let (ho, wo) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let map = h * w * c;
    let mut y = vec![f32::NEG_INFINITY; n * ho * wo * c];
    y.par_chunks_mut((ho * wo * c).max(1))
        .zip(x.par_chunks(map.max(1)))
        .for_each(|(ym, xm)| {
            for oy in 0..ho {
                for ox in 0..wo {
                    let out = &mut ym[(oy * wo + ox) * c..(oy * wo + ox + 1) * c];
                    for dy in 0..3 {
                        let Some(iy) = (oy * 2 + dy).checked_sub(1).filter(|&v| v < h) else {
                            continue;
                        };
                        for dx in 0..3 {
                            let Some(ix) = (ox * 2 + dx).checked_sub(1).filter(|&v| v < w) else {
                                continue;
                            };
                            let p = &xm[(iy * w + ix) * c..(iy * w + ix + 1) * c];
                            for (o, &v) in out.iter_mut().zip(p) {
                                *o = o.max(v);
                            }
                        }
                    }
                }
            }
        });
    (y, ho, wo)
}

// ---- training: the forward with what the backward reads, and the backward

/// The gradients of one encoder's parameters, in [`EngineResNet`]'s order
/// ([`EngineResNet::params`]), each in the engine's layout until
/// [`EngineResNet::burn_layouts`].
pub(crate) type ParamGrads = Vec<Vec<f32>>;

/// A GroupNorm's normalised input and `1 / sqrt(var + eps)` per map and
/// group.
struct GnTape {
    xhat: Vec<f32>,
    inv: Vec<f32>,
}

/// A block's input, its first GroupNorm and ReLU's output (the second
/// convolution's input) and its GroupNorms' tapes. Its output is the next
/// block's input (the last block's, the keypoints' input).
struct BlockTape {
    x: Vec<f32>,
    dims: (usize, usize),
    g1: GnTape,
    h1: Vec<f32>,
    mid: (usize, usize),
    g2: GnTape,
    gd: Option<GnTape>,
}

/// What the backward of one group of frames reads.
struct GroupTape {
    n: usize,
    crop: usize,
    x0: Vec<f32>,
    g1: GnTape,
    y1: Vec<f32>,
    /// Per pooled value, the index into `y1` of the value that won.
    pool: Vec<u32>,
    blocks: Vec<BlockTape>,
    x4: Vec<f32>,
    d4: (usize, usize),
    attn: Vec<f32>,
    coords: Vec<f32>,
    feat: Vec<f32>,
}

/// The forward of a batch of frames with what its backward reads
/// ([`EngineResNet::forward_train`]).
pub(crate) struct ResNetTape {
    groups: Vec<GroupTape>,
}

impl std::fmt::Debug for ResNetTape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let frames: usize = self.groups.iter().map(|g| g.n).sum();
        write!(f, "ResNetTape({frames} frames)")
    }
}

impl Gn {
    /// [`Gn::apply`] keeping the normalised input and the inverse
    /// deviations for [`Gn::backward`].
    fn apply_keep(
        &self,
        x: &mut [f32],
        n: usize,
        shortcut: Option<&[f32]>,
        relu: bool,
    ) -> Result<GnTape> {
        let c = self.gamma.len();
        if n == 0 || !x.len().is_multiple_of(n * c) {
            return Err(shape_error("image encoder (GroupNorm)"));
        }
        let map = x.len() / n;
        let cg = c / self.groups;
        let mut xhat = vec![0.0f32; x.len()];
        let mut inv = vec![0.0f32; n * self.groups];
        xhat.par_chunks_mut(map)
            .zip(inv.par_chunks_mut(self.groups))
            .zip(x.par_chunks(map))
            .for_each(|((xh, iv), xm)| {
                let (mean, inv64) = self.stats(xm);
                for (o, v) in iv.iter_mut().zip(&inv64) {
                    *o = *v as f32;
                }
                for (hp, px) in xh.chunks_exact_mut(c).zip(xm.chunks_exact(c)) {
                    for ci in 0..c {
                        let g = ci / cg;
                        hp[ci] = ((f64::from(px[ci]) - mean[g]) * inv64[g]) as f32;
                    }
                }
            });
        x.par_chunks_mut(map)
            .zip(xhat.par_chunks(map))
            .enumerate()
            .for_each(|(ni, (xm, xh))| {
                let sc = shortcut.map(|s| &s[ni * map..(ni + 1) * map]);
                for (pi, (px, hp)) in xm.chunks_exact_mut(c).zip(xh.chunks_exact(c)).enumerate() {
                    for ci in 0..c {
                        let mut v = hp[ci] * self.gamma[ci] + self.beta[ci];
                        if let Some(s) = sc {
                            v += s[pi * c + ci];
                        }
                        px[ci] = if relu { v.max(0.0) } else { v };
                    }
                }
            });
        Ok(GnTape { xhat, inv })
    }

    /// The input's gradient from the output's `dy` (before any shortcut
    /// and ReLU), adding the affine weights' gradients into `dgamma` and
    /// `dbeta`.
    fn backward(
        &self,
        dy: &[f32],
        tape: &GnTape,
        n: usize,
        dgamma: &mut [f32],
        dbeta: &mut [f32],
    ) -> Result<Vec<f32>> {
        let c = self.gamma.len();
        if dy.len() != tape.xhat.len() || n == 0 || !dy.len().is_multiple_of(n * c) {
            return Err(shape_error("image encoder (GroupNorm backward)"));
        }
        let map = dy.len() / n;
        let groups = self.groups;
        let cg = c / groups;
        let m = (map / c * cg) as f32;
        let mut dx = vec![0.0f32; dy.len()];
        let partial: Vec<(Vec<f64>, Vec<f64>)> = dx
            .par_chunks_mut(map)
            .zip(dy.par_chunks(map))
            .zip(tape.xhat.par_chunks(map))
            .zip(tape.inv.par_chunks(groups))
            .map(|(((dxm, dym), xh), iv)| {
                let (mut dg, mut db) = (vec![0.0f64; c], vec![0.0f64; c]);
                // per group: Σ dxhat and Σ dxhat xhat
                let (mut s1, mut s2) = (vec![0.0f64; groups], vec![0.0f64; groups]);
                for (dp, hp) in dym.chunks_exact(c).zip(xh.chunks_exact(c)) {
                    for ci in 0..c {
                        let (d, h) = (f64::from(dp[ci]), f64::from(hp[ci]));
                        dg[ci] += d * h;
                        db[ci] += d;
                        let dh = d * f64::from(self.gamma[ci]);
                        s1[ci / cg] += dh;
                        s2[ci / cg] += dh * h;
                    }
                }
                let (s1, s2): (Vec<f32>, Vec<f32>) = (
                    s1.iter().map(|&v| v as f32).collect(),
                    s2.iter().map(|&v| v as f32).collect(),
                );
                for ((op, dp), hp) in dxm
                    .chunks_exact_mut(c)
                    .zip(dym.chunks_exact(c))
                    .zip(xh.chunks_exact(c))
                {
                    for ci in 0..c {
                        let g = ci / cg;
                        let dh = dp[ci] * self.gamma[ci];
                        op[ci] = iv[g] / m * (m * dh - s1[g] - hp[ci] * s2[g]);
                    }
                }
                (dg, db)
            })
            .collect();
        for (dg, db) in partial {
            for ci in 0..c {
                dgamma[ci] += dg[ci] as f32;
                dbeta[ci] += db[ci] as f32;
            }
        }
        Ok(dx)
    }
}

/// col2im: the input's gradient `[n, h, w, c]` from the im2col rows'
/// gradient `[n ho wo, k² c]` of [`im2col_strided`], each map in parallel.
fn col2im_strided(
    dcols: &[f32],
    (n, h, w, c): (usize, usize, usize, usize),
    k: usize,
    s: usize,
    (ho, wo): (usize, usize),
) -> Vec<f32> {
    let row = k * k * c;
    let pad = k / 2;
    let mut dx = vec![0.0f32; n * h * w * c];
    dx.par_chunks_mut((h * w * c).max(1))
        .zip(dcols.par_chunks((ho * wo * row).max(1)))
        .for_each(|(dxm, dc)| {
            for oy in 0..ho {
                for ox in 0..wo {
                    let r = &dc[(oy * wo + ox) * row..(oy * wo + ox + 1) * row];
                    for dy in 0..k {
                        let Some(iy) = (oy * s + dy).checked_sub(pad).filter(|&v| v < h) else {
                            continue;
                        };
                        for dx_ in 0..k {
                            let Some(ix) = (ox * s + dx_).checked_sub(pad).filter(|&v| v < w)
                            else {
                                continue;
                            };
                            let t = &r[(dy * k + dx_) * c..(dy * k + dx_ + 1) * c];
                            let o = &mut dxm[(iy * w + ix) * c..(iy * w + ix + 1) * c];
                            for (ov, tv) in o.iter_mut().zip(t) {
                                *ov += tv;
                            }
                        }
                    }
                }
            }
        });
    dx
}

impl StridedConv {
    /// The backward of [`StridedConv::forward`] on input `x`
    /// (`[n, h, w, cin]`) from the output's gradient `dy` (`[n, ho, wo,
    /// cout]`): adds the weights' gradient (`[(dy, dx, cin), cout]`) into
    /// `gw` and the bias's into `gb` (where it has one), and gives the
    /// input's gradient with `want_dx`.
    fn backward(
        &self,
        x: &[f32],
        (n, h, w): (usize, usize, usize),
        dy: &[f32],
        grads: (&mut [f32], Option<&mut [f32]>),
        want_dx: bool,
    ) -> Result<Option<Vec<f32>>> {
        let c = &self.conv;
        let (k, cin, cout, s) = (c.k, c.cin, c.cout, self.stride);
        let (ho, wo) = (self.out_len(h), self.out_len(w));
        let rows = n * ho * wo;
        let taps = k * k * cin;
        let (gw, gb) = grads;
        if x.len() != n * h * w * cin || dy.len() != rows * cout || gw.len() != taps * cout {
            return Err(shape_error("image encoder (convolution backward)"));
        }
        let plain = k == 1 && s == 1;
        let cols_buf;
        let cols: &[f32] = if plain {
            x
        } else {
            cols_buf = im2col_strided(x, (n, h, w, cin), k, s, (ho, wo));
            &cols_buf
        };
        mm(
            "image encoder (weights' gradient)",
            gw,
            cout,
            transposed(cols, rows, taps),
            Mat::rows(dy, rows, cout),
            true,
        )?;
        if let Some(gb) = gb {
            add_row_sums(gb, dy);
        }
        if !want_dx {
            return Ok(None);
        }
        let dcols = super::fresh(
            "image encoder (input's gradient)",
            Mat::rows(dy, rows, cout),
            transposed(&c.w, taps, cout),
        )?;
        Ok(Some(if plain {
            dcols
        } else {
            col2im_strided(&dcols, (n, h, w, cin), k, s, (ho, wo))
        }))
    }
}

/// Adds the sum of `dy`'s rows (each `g.len()` wide) into `g`: a bias's
/// gradient.
fn add_row_sums(g: &mut [f32], dy: &[f32]) {
    for r in dy.chunks_exact(g.len().max(1)) {
        for (gv, v) in g.iter_mut().zip(r) {
            *gv += v;
        }
    }
}

/// [`Lin`]'s backward on its input `x` (`[rows, din]`) from `dy`: adds
/// the weights' (`[din, dout]`) and the bias's gradients, gives the
/// input's.
fn lin_backward(
    l: &Lin,
    x: &[f32],
    dy: &[f32],
    rows: usize,
    (gw, gb): (&mut [f32], &mut [f32]),
) -> Result<Vec<f32>> {
    let (din, dout) = (l.din, l.dout);
    let w = l
        .rows()
        .ok_or_else(|| shape_error("image encoder (a packed layer in training)"))?;
    mm(
        "image encoder (linear weights' gradient)",
        gw,
        dout,
        transposed(x, rows, din),
        Mat::rows(dy, rows, dout),
        true,
    )?;
    add_row_sums(gb, dy);
    super::fresh(
        "image encoder (linear input's gradient)",
        Mat::rows(dy, rows, dout),
        transposed(w, din, dout),
    )
}

/// A 3 x 3, stride-2, padding-1 max pool keeping the index of each
/// output's winner (the first of equal values, in tap order).
fn max_pool3_keep(
    x: &[f32],
    (n, h, w, c): (usize, usize, usize, usize),
) -> (Vec<f32>, Vec<u32>, usize, usize) {
    let (ho, wo) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let map = h * w * c;
    let mut y = vec![f32::NEG_INFINITY; n * ho * wo * c];
    let mut idx = vec![0u32; n * ho * wo * c];
    y.par_chunks_mut((ho * wo * c).max(1))
        .zip(idx.par_chunks_mut((ho * wo * c).max(1)))
        .enumerate()
        .for_each(|(ni, (ym, im))| {
            let xm = &x[ni * map..(ni + 1) * map];
            for oy in 0..ho {
                for ox in 0..wo {
                    let o = (oy * wo + ox) * c;
                    for dy in 0..3 {
                        let Some(iy) = (oy * 2 + dy).checked_sub(1).filter(|&v| v < h) else {
                            continue;
                        };
                        for dx in 0..3 {
                            let Some(ix) = (ox * 2 + dx).checked_sub(1).filter(|&v| v < w) else {
                                continue;
                            };
                            let p = (iy * w + ix) * c;
                            for ci in 0..c {
                                let v = xm[p + ci];
                                if v > ym[o + ci] {
                                    ym[o + ci] = v;
                                    im[o + ci] = (ni * map + p + ci) as u32;
                                }
                            }
                        }
                    }
                }
            }
        });
    (y, idx, ho, wo)
}

fn relu_mask(d: &mut [f32], out: &[f32]) {
    for (g, &y) in d.iter_mut().zip(out) {
        if y <= 0.0 {
            *g = 0.0;
        }
    }
}

impl EngineResNet {
    /// The parameters' sizes, in the order of [`ParamGrads`]: the first
    /// convolution and its GroupNorm (gamma, beta), each block's two
    /// convolutions and GroupNorms and its shortcut's, the keypoints'
    /// convolution and bias, `fc` and `proj` (weights, biases).
    fn param_sizes(&self) -> Vec<usize> {
        let conv = |c: &StridedConv| c.conv.w.len();
        let gn = |g: &Gn| g.gamma.len();
        let mut v = vec![conv(&self.conv1), gn(&self.gn1), gn(&self.gn1)];
        for b in &self.blocks {
            v.extend([conv(&b.conv1), gn(&b.gn1), gn(&b.gn1)]);
            v.extend([conv(&b.conv2), gn(&b.gn2), gn(&b.gn2)]);
            if let Some((c, g)) = &b.down {
                v.extend([conv(c), gn(g), gn(g)]);
            }
        }
        v.extend([conv(&self.keypoints), self.keypoints.conv.cout]);
        v.extend([self.fc.din * self.fc.dout, self.fc.dout]);
        v.extend([self.proj.din * self.proj.dout, self.proj.dout]);
        v
    }

    /// [`EngineResNet::forward`] keeping what [`EngineResNet::backward`]
    /// reads: the tokens and the tape. Build the encoder without packing
    /// for this (training's weights change at every step).
    pub(crate) fn forward_train(
        &self,
        frames: &[f32],
        n: usize,
        frame: Frame,
    ) -> Result<(Vec<f32>, ResNetTape)> {
        let size = frame.height * frame.width * 3;
        if frames.len() != n * size || frame.crop == 0 || frame.crop > frame.height.min(frame.width)
        {
            return Err(shape_error("image encoder (frames)"));
        }
        let mut out = Vec::with_capacity(n * self.dim());
        let mut groups = Vec::new();
        for first in (0..n).step_by(GROUP_FRAMES) {
            let count = GROUP_FRAMES.min(n - first);
            let (t, g) = self.forward_group_keep(
                &frames[first * size..(first + count) * size],
                count,
                frame,
            )?;
            out.extend(t);
            groups.push(g);
        }
        Ok((out, ResNetTape { groups }))
    }

    fn forward_group_keep(
        &self,
        frames: &[f32],
        n: usize,
        frame: Frame,
    ) -> Result<(Vec<f32>, GroupTape)> {
        let x0 = crop_scaled(frames, n, frame);
        let crop = frame.crop;
        let (mut y1, h1, w1) = self.conv1.forward(&x0, (n, crop, crop))?;
        let g1 = self.gn1.apply_keep(&mut y1, n, None, true)?;
        let c1 = self.conv1.conv.cout;
        let (mut x, pool, mut h, mut w) = max_pool3_keep(&y1, (n, h1, w1, c1));
        let mut blocks = Vec::with_capacity(self.blocks.len());
        for b in &self.blocks {
            let (mut z1, ho, wo) = b.conv1.forward(&x, (n, h, w))?;
            let bg1 = b.gn1.apply_keep(&mut z1, n, None, true)?;
            let (mut y, ho2, wo2) = b.conv2.forward(&z1, (n, ho, wo))?;
            let (shortcut, gd) = match &b.down {
                Some((c, g)) => {
                    let (mut s, ..) = c.forward(&x, (n, h, w))?;
                    let t = g.apply_keep(&mut s, n, None, false)?;
                    (s, Some(t))
                }
                None => (x.clone(), None),
            };
            if shortcut.len() != y.len() {
                return Err(shape_error("image encoder (shortcut)"));
            }
            let bg2 = b.gn2.apply_keep(&mut y, n, Some(&shortcut), true)?;
            blocks.push(BlockTape {
                x: std::mem::take(&mut x),
                dims: (h, w),
                g1: bg1,
                h1: z1,
                mid: (ho, wo),
                g2: bg2,
                gd,
            });
            (x, h, w) = (y, ho2, wo2);
        }
        let (kp, ..) = self.keypoints.forward(&x, (n, h, w))?;
        let (coords, attn) = spatial_softmax(&kp, n, (h, w), self.keypoints.conv.cout);
        let feat = self.fc.forward(&coords, n)?;
        let tokens = self.proj.forward(&feat, n)?;
        Ok((
            tokens,
            GroupTape {
                n,
                crop,
                x0,
                g1,
                y1,
                pool,
                blocks,
                x4: x,
                d4: (h, w),
                attn,
                coords,
                feat,
            },
        ))
    }

    /// The parameters' gradients ([`ParamGrads`], the engine's layouts)
    /// from the tokens' gradient `dtokens` (`[N, dim]`, the frames of
    /// [`EngineResNet::forward_train`] in order).
    pub(crate) fn backward(&self, tape: &ResNetTape, dtokens: &[f32]) -> Result<ParamGrads> {
        let mut g: ParamGrads = self
            .param_sizes()
            .into_iter()
            .map(|s| vec![0.0; s])
            .collect();
        let dim = self.dim();
        let frames: usize = tape.groups.iter().map(|t| t.n).sum();
        if dtokens.len() != frames * dim {
            return Err(shape_error("image encoder (tokens' gradient)"));
        }
        let mut first = 0;
        for t in &tape.groups {
            self.backward_group(t, &dtokens[first * dim..(first + t.n) * dim], &mut g)?;
            first += t.n;
        }
        Ok(g)
    }

    fn backward_group(&self, t: &GroupTape, dtok: &[f32], g: &mut ParamGrads) -> Result<()> {
        let n = t.n;
        let last = g.len();
        // proj, fc
        if last < 9 {
            return Err(shape_error("image encoder (parameters)"));
        }
        let [pw, pb] = slots(&mut g[last - 2..])?;
        let dfeat = lin_backward(&self.proj, &t.feat, dtok, n, (pw, pb))?;
        let [fw, fb] = slots(&mut g[last - 4..last - 2])?;
        let dcoords = lin_backward(&self.fc, &t.coords, &dfeat, n, (fw, fb))?;
        // the spatial softmax
        let (h, w) = t.d4;
        let hw = h * w;
        let k = self.keypoints.conv.cout;
        let mut dkp = vec![0.0f32; n * hw * k];
        for ni in 0..n {
            for ki in 0..k {
                let (dcx, dcy) = (
                    dcoords[ni * 2 * k + 2 * ki],
                    dcoords[ni * 2 * k + 2 * ki + 1],
                );
                let at = |p: usize| t.attn[(ni * hw + p) * k + ki];
                let da = |p: usize| dcx * grid(w, p % w) + dcy * grid(h, p / w);
                let dot: f32 = (0..hw).map(|p| at(p) * da(p)).sum();
                for p in 0..hw {
                    dkp[(ni * hw + p) * k + ki] = at(p) * (da(p) - dot);
                }
            }
        }
        let [kw, kb] = slots(&mut g[last - 6..last - 4])?;
        let mut dx = self
            .keypoints
            .backward(&t.x4, (n, h, w), &dkp, (kw, Some(kb)), true)?
            .ok_or_else(|| shape_error("image encoder"))?;
        // the blocks, last first; `a3` holds the stem's and the blocks'
        // gradients, three slots per convolution
        let a3 = &mut g[..last - 6];
        let mut slot = a3.len();
        for (i, (b, bt)) in self.blocks.iter().zip(&t.blocks).enumerate().rev() {
            let (h, w) = bt.dims;
            let (ho, wo) = bt.mid;
            let out = t.blocks.get(i + 1).map_or(&t.x4, |next| &next.x);
            relu_mask(&mut dx, out);
            let mut dxin = match (&b.down, &bt.gd) {
                (Some((c, gn)), Some(gt)) => {
                    slot -= 3;
                    let [gw, gg, gbeta] = slots(&mut a3[slot..slot + 3])?;
                    let dz = gn.backward(&dx, gt, n, gg, gbeta)?;
                    c.backward(&bt.x, (n, h, w), &dz, (gw, None), true)?
                        .ok_or_else(|| shape_error("image encoder"))?
                }
                (None, None) => dx.clone(),
                _ => return Err(shape_error("image encoder (shortcut)")),
            };
            slot -= 3;
            let [gw2, gg2, gb2] = slots(&mut a3[slot..slot + 3])?;
            let dz2 = b.gn2.backward(&dx, &bt.g2, n, gg2, gb2)?;
            let mut dh1 = b
                .conv2
                .backward(&bt.h1, (n, ho, wo), &dz2, (gw2, None), true)?
                .ok_or_else(|| shape_error("image encoder"))?;
            relu_mask(&mut dh1, &bt.h1);
            slot -= 3;
            let [gw1, gg1, gb1] = slots(&mut a3[slot..slot + 3])?;
            let dz1 = b.gn1.backward(&dh1, &bt.g1, n, gg1, gb1)?;
            let d = b
                .conv1
                .backward(&bt.x, (n, h, w), &dz1, (gw1, None), true)?
                .ok_or_else(|| shape_error("image encoder"))?;
            for (o, v) in dxin.iter_mut().zip(&d) {
                *o += v;
            }
            dx = dxin;
        }
        if slot != 3 {
            return Err(shape_error("image encoder (parameters)"));
        }
        // the max pool, the stem's ReLU, GroupNorm and convolution
        let mut dy1 = vec![0.0f32; t.y1.len()];
        for (&i, &d) in t.pool.iter().zip(&dx) {
            dy1[i as usize] += d;
        }
        relu_mask(&mut dy1, &t.y1);
        let [gw, gg, gbeta] = slots(&mut a3[..3])?;
        let dz = self.gn1.backward(&dy1, &t.g1, n, gg, gbeta)?;
        self.conv1
            .backward(&t.x0, (n, t.crop, t.crop), &dz, (gw, None), false)?;
        Ok(())
    }

    /// The gradients in burn's layouts (convolutions `[cout, cin, k, k]`,
    /// the rest as they are), beside each parameter's burn shape.
    pub(crate) fn burn_layouts(&self, g: ParamGrads) -> Result<Vec<(Vec<f32>, Vec<usize>)>> {
        let mut convs: Vec<&StridedConv> = vec![&self.conv1];
        for b in &self.blocks {
            convs.extend([&b.conv1, &b.conv2]);
            if let Some((c, _)) = &b.down {
                convs.push(c);
            }
        }
        let mut out = Vec::with_capacity(g.len());
        let mut it = g.into_iter();
        let mut next = || {
            it.next()
                .ok_or_else(|| shape_error("image encoder (parameters)"))
        };
        let conv_layout = |c: &Conv, v: Vec<f32>| {
            let (k, cin, cout) = (c.k, c.cin, c.cout);
            (
                super::conv_burn_layout(&v, cin, cout, k),
                vec![cout, cin, k, k],
            )
        };
        for c in convs {
            out.push(conv_layout(&c.conv, next()?));
            let c_out = c.conv.cout;
            out.push((next()?, vec![c_out]));
            out.push((next()?, vec![c_out]));
        }
        out.push(conv_layout(&self.keypoints.conv, next()?));
        out.push((next()?, vec![self.keypoints.conv.cout]));
        for l in [&self.fc, &self.proj] {
            out.push((next()?, vec![l.din, l.dout]));
            out.push((next()?, vec![l.dout]));
        }
        Ok(out)
    }
}

/// The ids of burn's encoder `e`'s parameters, in the order of
/// [`EngineResNet::burn_layouts`]; `None` where a GroupNorm has no affine
/// weights or a layer no bias that the engine's gradients include.
pub(crate) fn encoder_param_ids(e: &ResNetEncoder) -> Option<Vec<burn::module::ParamId>> {
    let mut ids = Vec::new();
    let mut push = |c: &Conv2d, g: &GroupNorm| -> Option<()> {
        ids.push(c.weight.id);
        ids.push(g.gamma.as_ref()?.id);
        ids.push(g.beta.as_ref()?.id);
        Some(())
    };
    push(&e.conv1, &e.bn1)?;
    for b in &e.blocks {
        push(&b.conv1, &b.bn1)?;
        push(&b.conv2, &b.bn2)?;
        if let (Some(c), Some(g)) = (&b.downsample_conv, &b.downsample_bn) {
            push(c, g)?;
        }
    }
    ids.push(e.keypoints.weight.id);
    ids.push(e.keypoints.bias.as_ref()?.id);
    for l in [&e.fc, &e.proj] {
        ids.push(l.weight.id);
        ids.push(l.bias.as_ref()?.id);
    }
    Some(ids)
}

/// The `N` gradient slots `s` as slices (a convolution's and its
/// GroupNorm's three, a linear layer's two).
fn slots<const N: usize>(s: &mut [Vec<f32>]) -> Result<[&mut [f32]; N]> {
    let v: Vec<&mut [f32]> = s.iter_mut().map(Vec::as_mut_slice).collect();
    v.try_into()
        .map_err(|_| shape_error("image encoder (parameters)"))
}

/// The spatial softmax's grid coordinate `i` of `m` on `[-1, 1]`.
fn grid(m: usize, i: usize) -> f32 {
    if m > 1 {
        -1.0 + 2.0 * i as f32 / (m - 1) as f32
    } else {
        0.0
    }
}

/// Per map and keypoint of `kp` (`[n, h w, K]`), the softmax over the
/// pixels and the expected `(x, y)`: the coordinates `[n, 2 K]` and the
/// softmax `[n, h w, K]`.
fn spatial_softmax(kp: &[f32], n: usize, (h, w): (usize, usize), k: usize) -> (Vec<f32>, Vec<f32>) {
    let hw = h * w;
    let mut coords = vec![0.0f32; n * 2 * k];
    let mut attn = vec![0.0f32; n * hw * k];
    for ni in 0..n {
        let km = &kp[ni * hw * k..(ni + 1) * hw * k];
        for ki in 0..k {
            let max = (0..hw)
                .map(|p| km[p * k + ki])
                .fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = (0..hw).map(|p| (km[p * k + ki] - max).exp()).collect();
            let total: f32 = e.iter().sum();
            let (mut ex, mut ey) = (0.0f32, 0.0f32);
            for (p, ev) in e.iter().enumerate() {
                let a = ev / total;
                attn[(ni * hw + p) * k + ki] = a;
                ex += a * grid(w, p % w);
                ey += a * grid(h, p / w);
            }
            coords[ni * 2 * k + 2 * ki] = ex;
            coords[ni * 2 * k + 2 * ki + 1] = ey;
        }
    }
    (coords, attn)
}

/// The frames' centre crops scaled from `[0, 255]` to `[-1, 1]`, as burn's
/// encoder computes them (`x * (2 / 255) - 1`): `[n, crop, crop, 3]`.
fn crop_scaled(frames: &[f32], n: usize, frame: Frame) -> Vec<f32> {
    let Frame {
        height,
        width,
        crop,
    } = frame;
    let (top, left) = ((height - crop) / 2, (width - crop) / 2);
    let scale = 2.0f32 / 255.0;
    let mut x = Vec::with_capacity(n * crop * crop * 3);
    for fr in frames.chunks_exact(height * width * 3).take(n) {
        for y in top..top + crop {
            let row = &fr[(y * width + left) * 3..(y * width + left + crop) * 3];
            x.extend(row.iter().map(|v| v * scale - 1.0));
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Param;
    use burn::prelude::*;
    use burn::tensor::Distribution;

    /// Random GroupNorm affine weights, so the affine is exercised.
    fn shake(g: &mut GroupNorm, device: &Device) {
        let c = g.num_channels;
        g.gamma = Some(Param::from_tensor(Tensor::random(
            [c],
            Distribution::Uniform(0.5, 1.5),
            device,
        )));
        g.beta = Some(Param::from_tensor(Tensor::random(
            [c],
            Distribution::Uniform(-0.3, 0.3),
            device,
        )));
    }

    /// An encoder of 8 keypoints, 16 features and 24-wide tokens with its
    /// GroupNorms' affine weights random, and `frames` random frames of
    /// `height x width` (one batch entry).
    fn encoder_and_frames(
        device: &Device,
        (frames, height, width): (usize, usize, usize),
    ) -> (ResNetEncoder, Tensor<3>) {
        let mut enc = ResNetEncoder::new(8, 16, 24, device);
        shake(&mut enc.bn1, device);
        for b in &mut enc.blocks {
            shake(&mut b.bn1, device);
            shake(&mut b.bn2, device);
            if let Some(g) = &mut b.downsample_bn {
                shake(g, device);
            }
        }
        let x = Tensor::<3>::random(
            [1, frames, height * width * 3],
            Distribution::Uniform(0.0, 255.0),
            device,
        );
        (enc, x)
    }

    #[test]
    fn the_engines_encoder_gives_burns_tokens() {
        let device = Device::flex();
        // a small geometry (maps 24, 12, 12, 6, 3, 2) and Push-T's (96 x 96
        // cropped to 84: maps 42, 21, 21, 11, 6, 3): odd sides, stride-2
        // convolutions on odd maps, Winograd's tiles over odd maps and the
        // im2col product on the smallest. (A last map of 1 x 1 would make
        // every token the same: its spatial softmax is 1 at the centre.)
        for (frames, height, width, crop) in [(3, 56, 52, 48), (2, 96, 96, 84)] {
            let (enc, x) = encoder_and_frames(&device, (frames, height, width));
            let frame = Frame {
                height,
                width,
                crop,
            };
            let want = enc
                .forward(x.clone(), frame)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let xs = x.into_data().try_to_vec::<f32>().unwrap();
            for pack in [true, false] {
                let engine = EngineResNet::new(&enc, pack).unwrap();
                assert_eq!(engine.dim(), 24);
                let got = engine.forward(&xs, frames, frame).unwrap();
                assert_eq!(got.len(), want.len());
                let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let spread = want[..24]
                    .iter()
                    .zip(&want[24..48])
                    .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    spread > 1e-3 * scale,
                    "a degenerate test: two frames' tokens differ by {spread}"
                );
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (g - w).abs() <= 1e-4 * (1.0 + scale),
                        "{height} x {width} / {crop}, packed {pack}: value {i}: {g} vs {w}"
                    );
                }
            }
        }
    }

    /// The encoder's parameters' gradients as burn's autodiff gives them,
    /// in [`EngineResNet::burn_layouts`]'s order, by their shapes there.
    fn burn_grads(
        enc: &ResNetEncoder,
        grads: &burn::optim::GradientsParams,
        shapes: &[Vec<usize>],
    ) -> Vec<Vec<f32>> {
        let ids = encoder_param_ids(enc).unwrap();
        assert_eq!(ids.len(), shapes.len());
        ids.iter()
            .zip(shapes)
            .map(|(&id, shape)| {
                let t = match shape.len() {
                    1 => grads.get::<1>(id).map(|t| t.into_data()),
                    2 => grads.get::<2>(id).map(|t| t.into_data()),
                    _ => grads.get::<4>(id).map(|t| t.into_data()),
                };
                let t = t.unwrap();
                assert_eq!(&t.shape().to_vec(), shape);
                t.try_to_vec::<f32>().unwrap()
            })
            .collect()
    }

    #[test]
    fn the_engines_encoder_gradients_are_burns() {
        let device = Device::flex().autodiff();
        for (frames, height, width, crop) in [(3, 56, 52, 48), (2, 96, 96, 84)] {
            let (enc, x) = encoder_and_frames(&device, (frames, height, width));
            let frame = Frame {
                height,
                width,
                crop,
            };
            let r = Tensor::<3>::random([1, frames, 24], Distribution::Uniform(-1.0, 1.0), &device);
            let tokens = enc.forward(x.clone(), frame);
            let want_tokens = tokens.clone().into_data().try_to_vec::<f32>().unwrap();
            let grads = burn::optim::GradientsParams::from_grads(
                (tokens * r.clone()).sum().backward(),
                &enc,
            );
            let engine = EngineResNet::new(&enc, false).unwrap();
            let xs = x.into_data().try_to_vec::<f32>().unwrap();
            let (got_tokens, tape) = engine.forward_train(&xs, frames, frame).unwrap();
            let scale = want_tokens.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (g, w) in got_tokens.iter().zip(&want_tokens) {
                assert!((g - w).abs() <= 1e-4 * (1.0 + scale), "tokens: {g} vs {w}");
            }
            let rs = r.into_data().try_to_vec::<f32>().unwrap();
            let got = engine
                .burn_layouts(engine.backward(&tape, &rs).unwrap())
                .unwrap();
            let shapes: Vec<Vec<usize>> = got.iter().map(|(_, s)| s.clone()).collect();
            let want = burn_grads(&enc, &grads, &shapes);
            assert_eq!(got.len(), want.len());
            for (i, ((g, shape), w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.len(), w.len(), "parameter {i}");
                assert_eq!(shape.iter().product::<usize>(), w.len(), "parameter {i}");
                let scale = w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let err = g
                    .iter()
                    .zip(w)
                    .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    err <= 1e-3 * scale + 1e-6,
                    "{height} x {width} / {crop}: parameter {i} ({shape:?}): off by {err} at scale {scale}"
                );
            }
        }
    }

    #[test]
    fn the_engines_encoder_refuses_frames_of_another_size() {
        let device = Device::flex();
        let enc = ResNetEncoder::new(4, 8, 16, &device);
        let engine = EngineResNet::new(&enc, true).unwrap();
        let frame = Frame {
            height: 40,
            width: 40,
            crop: 32,
        };
        let err = engine
            .forward(&vec![0.0; 40 * 40 * 3 - 1], 1, frame)
            .unwrap_err()
            .to_string();
        assert!(err.contains("40 x 40 x 3 cropped to 32"), "{err}");
        let big = Frame { crop: 48, ..frame };
        assert!(engine.forward(&vec![0.0; 40 * 40 * 3], 1, big).is_err());
        // and an empty batch is no tokens
        assert_eq!(engine.forward(&[], 0, frame).unwrap(), Vec::<f32>::new());
    }
}
