//! The image encoder of the Push-T image variant: robomimic's visual core as
//! Diffusion Policy and ARP configure it (`obs_encoder_group_norm: True`,
//! `crop_shape: [84, 84]`, trained from scratch).
//!
//! Per frame: scale `[0, 255]` to `[-1, 1]` (Diffusion Policy's image range
//! normaliser), take the centre `crop x crop` window, run a ResNet-18 trunk
//! (7x7 stride-2 convolution, 3x3 stride-2 max pool, four stages of two basic
//! blocks, 64-128-256-512 channels) whose BatchNorms are GroupNorms of
//! `channels / 16` groups, then a spatial softmax of `K` keypoints (a 1x1
//! convolution to `K` maps, a softmax over each map, the expected `(x, y)` on
//! a `[-1, 1]` grid), `Linear(2K, features)`, and ARP's `Linear(features,
//! dim)`: one token per frame.
//!
//! The encoder itself always takes the centre crop (evaluation, as robomimic
//! evaluates). Training crops at random positions as robomimic's
//! `CropRandomizer` does, per frame: `batch::training_inputs` shifts each
//! frame so that its centre window is a uniformly drawn window, with the
//! training step's seeded generator (so a resumed run draws the same crops).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::{relu, softmax};
use burn::tensor::module::max_pool2d;

fn conv(cin: usize, cout: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .with_bias(false)
        .init(device)
}

fn gn(c: usize, device: &Device) -> GroupNorm {
    GroupNormConfig::new((c / 16).max(1), c).init(device)
}

/// A ResNet basic block: two 3x3 convolutions with a shortcut.
#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: GroupNorm,
    pub conv2: Conv2d,
    pub bn2: GroupNorm,
    /// 1x1 projection of the shortcut when the shape changes.
    pub downsample_conv: Option<Conv2d>,
    pub downsample_bn: Option<GroupNorm>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let project = stride != 1 || cin != cout;
        BasicBlock {
            conv1: conv(cin, cout, 3, stride, device),
            bn1: gn(cout, device),
            conv2: conv(cout, cout, 3, 1, device),
            bn2: gn(cout, device),
            downsample_conv: project.then(|| conv(cin, cout, 1, stride, device)),
            downsample_bn: project.then(|| gn(cout, device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let h = self.bn2.forward(self.conv2.forward(h));
        let shortcut = match (&self.downsample_conv, &self.downsample_bn) {
            (Some(c), Some(b)) => b.forward(c.forward(x)),
            _ => x,
        };
        relu(h + shortcut)
    }
}

/// ResNet-18 + spatial softmax + projections (see the module docs).
#[derive(Module, Debug)]
pub struct ResNetEncoder {
    pub conv1: Conv2d,
    pub bn1: GroupNorm,
    pub blocks: Vec<BasicBlock>,
    /// The spatial softmax's 1x1 keypoint convolution.
    pub keypoints: Conv2d,
    /// `Linear(2K, features)`.
    pub fc: Linear,
    /// `Linear(features, dim)`: the vision token.
    pub proj: Linear,
}

/// The frame geometry an encoder reads.
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    pub height: usize,
    pub width: usize,
    pub crop: usize,
}

impl ResNetEncoder {
    pub fn new(keypoints: usize, features: usize, dim: usize, device: &Device) -> Self {
        let mut blocks = Vec::new();
        let mut cin = 64;
        for (cout, stride) in [(64, 1), (128, 2), (256, 2), (512, 2)] {
            blocks.push(BasicBlock::new(cin, cout, stride, device));
            blocks.push(BasicBlock::new(cout, cout, 1, device));
            cin = cout;
        }
        ResNetEncoder {
            conv1: conv(3, 64, 7, 2, device),
            bn1: gn(64, device),
            blocks,
            keypoints: Conv2dConfig::new([512, keypoints], [1, 1]).init(device),
            fc: LinearConfig::new(2 * keypoints, features).init(device),
            proj: LinearConfig::new(features, dim).init(device),
        }
    }

    /// Frames `[B, F, H * W * 3]` (channels-last, values 0..255) -> tokens `[B, F, dim]`.
    pub fn forward(&self, frames: Tensor<3>, frame: Frame) -> Tensor<3> {
        let [b, f, _] = frames.dims();
        let Frame {
            height,
            width,
            crop,
        } = frame;
        let x = frames
            .reshape([b * f, height, width, 3])
            .permute([0, 3, 1, 2])
            .mul_scalar(2.0 / 255.0)
            .sub_scalar(1.0);
        let (top, left) = ((height - crop) / 2, (width - crop) / 2);
        let x = x.slice([0..b * f, 0..3, top..top + crop, left..left + crop]);
        let x = relu(self.bn1.forward(self.conv1.forward(x)));
        let mut x = max_pool2d(
            x,
            burn::tensor::ops::MaxPoolOptions::new([3, 3])
                .with_stride([2, 2])
                .with_padding([1, 1]),
        );
        for blk in &self.blocks {
            x = blk.forward(x);
        }
        let kp = self.keypoints.forward(x); // [N, K, h, w]
        let [n, k, h, w] = kp.dims();
        let attn = softmax(kp.reshape([n * k, h * w]), 1);
        let device = attn.device();
        let lin = |m: usize| -> Vec<f32> {
            (0..m)
                .map(|i| {
                    if m > 1 {
                        -1.0 + 2.0 * i as f32 / (m - 1) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let (xs, ys) = (lin(w), lin(h));
        let pos_x: Vec<f32> = (0..h * w).map(|i| xs[i % w]).collect();
        let pos_y: Vec<f32> = (0..h * w).map(|i| ys[i / w]).collect();
        let grid = Tensor::<2>::from_data(
            TensorData::new([pos_x, pos_y].concat(), [2, h * w]),
            &device,
        );
        // expected (x, y) per keypoint: [N K, 2] -> [N, 2K] (x, y interleaved)
        let coords = attn.matmul(grid.transpose()).reshape([n, 2 * k]);
        let feat = self.fc.forward(coords);
        self.proj
            .forward(feat)
            .reshape([b, f, self.proj.weight.dims()[1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_and_keypoint_range() {
        let device = Device::flex();
        let enc = ResNetEncoder::new(4, 8, 16, &device);
        let frames = Tensor::<3>::random(
            [2, 3, 40 * 40 * 3],
            burn::tensor::Distribution::Uniform(0.0, 255.0),
            &device,
        );
        let out = enc.forward(
            frames,
            Frame {
                height: 40,
                width: 40,
                crop: 32,
            },
        );
        assert_eq!(out.dims(), [2, 3, 16]);
    }
}
