//! The backbone's layer shapes, as plain data: which ResNet ([`Backbone`],
//! its widths and blocks) and every convolution it runs on an `s x s`
//! image. The config (memory estimate), the network and the kernels' tests
//! read them here, so none of them imports another for shapes.

use super::error::ModelError;
use serde::{Deserialize, Serialize};

/// The image branch's CNN.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    Resnet18,
    Resnet34,
    /// ResNet-shaped, widths 8-16-32-64, one BasicBlock per stage (tests, CPU experiments).
    Small,
}

impl std::str::FromStr for Backbone {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "resnet18" => Ok(Backbone::Resnet18),
            "resnet34" => Ok(Backbone::Resnet34),
            "small" => Ok(Backbone::Small),
            _ => Err(ModelError::Config(format!(
                "unknown backbone `{s}` (resnet18|resnet34|small)"
            ))),
        }
    }
}

impl Backbone {
    /// Output channels of stem and the four stages.
    pub fn widths(&self) -> [usize; 4] {
        match self {
            Backbone::Resnet18 | Backbone::Resnet34 => [64, 128, 256, 512],
            Backbone::Small => [8, 16, 32, 64],
        }
    }

    /// BasicBlocks per stage.
    pub fn blocks(&self) -> [usize; 4] {
        match self {
            Backbone::Resnet18 => [2, 2, 2, 2],
            Backbone::Resnet34 => [3, 4, 6, 3],
            Backbone::Small => [1, 1, 1, 1],
        }
    }

    /// Channels of the final feature map (input of the GAP).
    pub fn out_channels(&self) -> usize {
        self.widths()[3]
    }
}

/// One convolution of the backbone as it runs on an `s x s` image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvLayerShape {
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    /// Input height = width, pixels.
    pub size_in: usize,
}

impl ConvLayerShape {
    /// Output height = width, pixels.
    pub fn size_out(&self) -> usize {
        (self.size_in + 2 * self.pad - self.k) / self.stride + 1
    }

    /// Multiply-accumulates per image.
    pub fn macs(&self) -> u64 {
        let o = self.size_out();
        (o * o * self.cout * self.cin * self.k * self.k) as u64
    }
}

/// Every convolution of the backbone in execution order (stem, then per
/// block conv1, conv2 and the downsample if any) for an `s x s` image.
pub fn conv_layers(kind: Backbone, s: usize) -> Vec<ConvLayerShape> {
    let widths = kind.widths();
    let stem = ConvLayerShape {
        cin: 3,
        cout: widths[0],
        k: 7,
        stride: 2,
        pad: 3,
        size_in: s,
    };
    let mut out = vec![stem];
    // after the stem and the 3x3/2 max pool
    let mut h = (stem.size_out() + 2 - 3) / 2 + 1;
    let mut cin = widths[0];
    for (i, (&w, &n)) in widths.iter().zip(kind.blocks().iter()).enumerate() {
        for j in 0..n {
            let stride = if i > 0 && j == 0 { 2 } else { 1 };
            let c1 = ConvLayerShape {
                cin,
                cout: w,
                k: 3,
                stride,
                pad: 1,
                size_in: h,
            };
            let ho = c1.size_out();
            out.push(c1);
            out.push(ConvLayerShape {
                cin: w,
                cout: w,
                k: 3,
                stride: 1,
                pad: 1,
                size_in: ho,
            });
            if stride != 1 || cin != w {
                out.push(ConvLayerShape {
                    cin,
                    cout: w,
                    k: 1,
                    stride,
                    pad: 0,
                    size_in: h,
                });
            }
            h = ho;
            cin = w;
        }
    }
    out
}

/// Multiply-accumulates of the backbone for one `s x s` image.
pub fn backbone_macs(kind: Backbone, s: usize) -> u64 {
    conv_layers(kind, s).iter().map(ConvLayerShape::macs).sum()
}
