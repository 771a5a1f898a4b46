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
        let (groups, cg) = (self.groups, c / self.groups);
        let per_group = (map / c * cg) as f64;
        x.par_chunks_mut(map).enumerate().for_each(|(ni, xm)| {
            // the statistics in f64, mean first then the squared deviations,
            // as burn's group_norm takes them (biased variance)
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
            let inv: Vec<f64> = sq
                .chunks_exact(cg)
                .map(|g| 1.0 / (g.iter().sum::<f64>() / per_group + self.eps).sqrt())
                .collect();
            // y = x a + b per channel
            let (mut a, mut b) = (vec![0.0f32; c], vec![0.0f32; c]);
            for ci in 0..c {
                let g = ci / cg;
                let scale = inv[g] * f64::from(self.gamma[ci]);
                a[ci] = scale as f32;
                b[ci] = (f64::from(self.beta[ci]) - mean[g] * scale) as f32;
            }
            debug_assert_eq!(mean.len(), groups);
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
        let Frame {
            height,
            width,
            crop,
        } = frame;
        let (top, left) = ((height - crop) / 2, (width - crop) / 2);
        // [0, 255] -> [-1, 1] and the centre crop, as burn's encoder
        // computes them (x * (2 / 255) - 1)
        let scale = 2.0f32 / 255.0;
        let mut x = Vec::with_capacity(n * crop * crop * 3);
        for fr in frames.chunks_exact(height * width * 3) {
            for y in top..top + crop {
                let row = &fr[(y * width + left) * 3..(y * width + left + crop) * 3];
                x.extend(row.iter().map(|v| v * scale - 1.0));
            }
        }
        let (mut x, h, w) = self.conv1.forward(&x, (n, crop, crop))?;
        self.gn1.apply(&mut x, n, None, true)?;
        let (mut x, mut h, mut w) = max_pool3(&x, (n, h, w, self.conv1.conv.cout));
        for b in &self.blocks {
            (x, h, w) = b.forward(&x, (n, h, w))?;
        }
        let (kp, ..) = self.keypoints.forward(&x, (n, h, w))?; // [n, h w, K]
        let k = self.keypoints.conv.cout;
        let hw = h * w;
        let lin = |m: usize, i: usize| {
            if m > 1 {
                -1.0 + 2.0 * i as f32 / (m - 1) as f32
            } else {
                0.0
            }
        };
        // the spatial softmax: per map and keypoint, the expected (x, y)
        let mut coords = vec![0.0f32; n * 2 * k];
        for (km, cm) in kp.chunks_exact(hw * k).zip(coords.chunks_exact_mut(2 * k)) {
            for ki in 0..k {
                let max = (0..hw)
                    .map(|p| km[p * k + ki])
                    .fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = (0..hw).map(|p| (km[p * k + ki] - max).exp()).collect();
                let total: f32 = e.iter().sum();
                let (mut ex, mut ey) = (0.0f32, 0.0f32);
                for (p, ev) in e.iter().enumerate() {
                    let a = ev / total;
                    ex += a * lin(w, p % w);
                    ey += a * lin(h, p / w);
                }
                cm[2 * ki] = ex;
                cm[2 * ki + 1] = ey;
            }
        }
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

    #[test]
    fn the_engines_encoder_gives_burns_tokens() {
        let device = Device::flex();
        // a small geometry (maps 24, 12, 12, 6, 3, 2) and Push-T's (96 x 96
        // cropped to 84: maps 42, 21, 21, 11, 6, 3): odd sides, stride-2
        // convolutions on odd maps, Winograd's tiles over odd maps and the
        // im2col product on the smallest. (A last map of 1 x 1 would make
        // every token the same: its spatial softmax is 1 at the centre.)
        for (frames, height, width, crop) in [(3, 56, 52, 48), (2, 96, 96, 84)] {
            let mut enc = ResNetEncoder::new(8, 16, 24, &device);
            shake(&mut enc.bn1, &device);
            for b in &mut enc.blocks {
                shake(&mut b.bn1, &device);
                shake(&mut b.bn2, &device);
                if let Some(g) = &mut b.downsample_bn {
                    shake(g, &device);
                }
            }
            let frame = Frame {
                height,
                width,
                crop,
            };
            let x = Tensor::<3>::random(
                [1, frames, height * width * 3],
                Distribution::Uniform(0.0, 255.0),
                &device,
            );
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
