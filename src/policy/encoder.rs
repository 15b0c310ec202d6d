//! The frozen DINOv2 encoder (ViT-S/14 in the paper): patch conv, CLS,
//! interpolated position embeddings, pre-norm blocks with LayerScale, final
//! LayerNorm; all tokens come out (CLS first).
//!
//! Weights are held under their official `facebookresearch/dinov2` names
//! (module path = weight name); `names::canonical` maps other spellings.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::RngCore;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::error::{PolicyError, Result, bounded};
use super::names::{self, NameSource, Part};

/// ImageNet statistics DINOv2 was trained with.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// DINOv2's LayerNorm epsilon (not PyTorch's default 1e-5).
const LN_EPS: f64 = 1e-6;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    pub dim: i64,
    pub depth: i64,
    pub heads: i64,
    pub mlp: i64,
    pub patch: i64,
    /// Side of the square input the encoder sees (224 in the paper).
    pub image: i64,
    /// Side of the position-embedding grid stored in the weights (37 for DINOv2).
    pub grid: i64,
}

impl EncoderConfig {
    /// DINOv2 ViT-S/14 at 224x224: 257 tokens of 384.
    pub const VITS14: EncoderConfig = EncoderConfig { dim: 384, depth: 12, heads: 6, mlp: 1536, patch: 14, image: 224, grid: 37 };
    /// A tiny one for tests: 56x56 input, 17 tokens of 32.
    pub const TINY: EncoderConfig = EncoderConfig { dim: 32, depth: 2, heads: 2, mlp: 128, patch: 14, image: 56, grid: 5 };
    /// The demo policy's: 112x112 input, 65 tokens of 64 (a CPU keeps 30 Hz).
    pub const DEMO: EncoderConfig = EncoderConfig { dim: 64, depth: 2, heads: 2, mlp: 128, patch: 14, image: 112, grid: 8 };

    /// The encoder a head preset pairs with.
    pub fn for_preset(preset: &str) -> EncoderConfig {
        match preset {
            "paper" => Self::VITS14,
            "demo" => Self::DEMO,
            _ => Self::TINY,
        }
    }

    pub fn patches_per_side(&self) -> i64 {
        self.image / self.patch
    }
    /// Tokens per frame, CLS included.
    /// Floating-point operations of one frame's forward pass (multiply and
    /// add counted apart): the patch projection, and per block the four
    /// linear layers and attention's two products.
    pub fn flops(&self) -> f64 {
        let (p, d) = (self.tokens() as f64, self.dim as f64);
        let patch = 2.0 * (p - 1.0) * (3.0 * (self.patch * self.patch) as f64) * d;
        let block = 2.0 * p * d * (3.0 * d + d + 2.0 * self.mlp as f64) + 2.0 * 2.0 * p * p * d;
        patch + self.depth as f64 * block
    }

    pub fn tokens(&self) -> i64 {
        self.patches_per_side() * self.patches_per_side() + 1
    }

    /// Every tensor the weights must hold, with its shape, in canonical order.
    pub fn expected(&self) -> Vec<(String, Vec<i64>)> {
        let d = self.dim;
        let mut v = vec![
            ("cls_token".to_string(), vec![1, 1, d]),
            ("pos_embed".to_string(), vec![1, self.grid * self.grid + 1, d]),
            ("mask_token".to_string(), vec![1, d]),
            ("patch_embed.proj.weight".to_string(), vec![d, 3, self.patch, self.patch]),
            ("patch_embed.proj.bias".to_string(), vec![d]),
        ];
        for i in 0..self.depth {
            let b = |s: &str| format!("blocks.{i}.{s}");
            v.extend([
                (b("norm1.weight"), vec![d]),
                (b("norm1.bias"), vec![d]),
                (b("attn.qkv.weight"), vec![3 * d, d]),
                (b("attn.qkv.bias"), vec![3 * d]),
                (b("attn.proj.weight"), vec![d, d]),
                (b("attn.proj.bias"), vec![d]),
                (b("ls1.gamma"), vec![d]),
                (b("norm2.weight"), vec![d]),
                (b("norm2.bias"), vec![d]),
                (b("mlp.fc1.weight"), vec![self.mlp, d]),
                (b("mlp.fc1.bias"), vec![self.mlp]),
                (b("mlp.fc2.weight"), vec![d, self.mlp]),
                (b("mlp.fc2.bias"), vec![d]),
                (b("ls2.gamma"), vec![d]),
            ]);
        }
        v.push(("norm.weight".to_string(), vec![d]));
        v.push(("norm.bias".to_string(), vec![d]));
        v
    }

    pub fn parameter_count(&self) -> i64 {
        self.expected().iter().map(|(_, s)| s.iter().product::<i64>()).sum()
    }

    /// The first thing wrong with these dimensions, checked before anything
    /// is allocated: within the DINOv2 family (ViT-S/14 is dim 384, depth
    /// 12, 6 heads, MLP 1,536, patch 14, grid 37; ViT-g/14 is 1,536 wide and
    /// 40 deep), input at most 518 pixels as DINOv2 was trained.
    pub fn check(&self) -> Result<()> {
        bounded("encoder dim", self.dim, 1, 1536)?;
        bounded("encoder depth", self.depth, 0, 40)?;
        bounded("encoder heads", self.heads, 1, 64)?;
        bounded("encoder mlp", self.mlp, 1, 8192)?;
        bounded("encoder patch", self.patch, 1, 32)?;
        bounded("encoder image", self.image, self.patch, 518)?;
        bounded("encoder grid", self.grid, 1, 64)?;
        if self.dim % self.heads != 0 {
            return Err(PolicyError::Input(format!("encoder dim = {} does not divide by heads = {}", self.dim, self.heads)));
        }
        Ok(())
    }
}

/// Where the encoder's weights come from (recorded in policy.toml).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum EncoderSource {
    /// Seeded synthetic weights (see [`Encoder::synthetic`]).
    Synthetic { seed: u64, config: EncoderConfig },
    /// A weights file (official or Hugging Face names); a relative path is
    /// relative to the checkpoint. Without `config` it is read off the
    /// weights (heads = dim / 64, input 224).
    File {
        path: PathBuf,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        config: Option<EncoderConfig>,
    },
    /// The simulator's ground truth in place of frame tokens
    /// (`sim::truth::TruthView::tokens`, layout `version`): the ceiling of
    /// perception, on a simulated rig in lockstep only. `config` gives the
    /// tokens' shape (its weights are none).
    Truth {
        version: u32,
        config: EncoderConfig,
        /// The truth as a trained perception sees it from the frame and the
        /// goal image (`learn::perception`, its folder), not the simulator's
        /// own: a head trained on these drives on what a camera shows.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        seen_by: Option<PathBuf>,
    },
}

/// The layout of the ground-truth tokens (`EncoderSource::Truth`).
pub const TRUTH_VERSION: u32 = 1;

/// Why a ground-truth policy cannot see a camera.
pub const TRUTH_ONLY: &str = "this policy reads the simulator's ground truth (encoder kind `truth`), not camera frames: run it with `cathnav trial --mode lockstep` on the simulated rig";

impl EncoderSource {
    /// Its tokens' shape, where the source says it.
    pub fn config(&self) -> Option<EncoderConfig> {
        match self {
            EncoderSource::Synthetic { config, .. } | EncoderSource::Truth { config, .. } => Some(*config),
            EncoderSource::File { config, .. } => *config,
        }
    }

    pub fn is_truth(&self) -> bool {
        matches!(self, EncoderSource::Truth { .. })
    }

    /// The perception that sees the truth for this source, if one does.
    pub fn seen_by(&self) -> Option<&Path> {
        match self {
            EncoderSource::Truth { seen_by: Some(p), .. } => Some(p),
            _ => None,
        }
    }
}

/// How the position embeddings are resampled to the input's patch grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interpolation {
    /// `facebookresearch/dinov2`: bicubic, scale factor (g + 0.1) / M, no antialias.
    Official,
    /// `transformers` Dinov2Embeddings: bicubic to size g x g.
    HuggingFace,
}

impl From<NameSource> for Interpolation {
    fn from(s: NameSource) -> Self {
        match s {
            NameSource::Official => Interpolation::Official,
            NameSource::HuggingFace => Interpolation::HuggingFace,
        }
    }
}

/// Resamples `pos` [1, 1 + M*M, d] to [1, 1 + g*g, d], float32, as `how` does.
pub fn interpolate_pos(pos: &Tensor, g: i64, how: Interpolation) -> Result<Tensor> {
    let size = pos.size();
    if size.len() != 3 || size[0] != 1 {
        return Err(PolicyError::Input(format!("position embeddings have shape {size:?}, expected [1, 1+M*M, d]")));
    }
    let (n, d) = (size[1] - 1, size[2]);
    let m = (n as f64).sqrt().round() as i64;
    if m * m != n {
        return Err(PolicyError::Input(format!("position embeddings hold {n} patch positions, not a square grid")));
    }
    if m == g {
        return Ok(pos.to_kind(Kind::Float));
    }
    let pos = pos.to_kind(Kind::Float);
    let cls = pos.f_narrow(1, 0, 1)?;
    let grid = pos.f_narrow(1, 1, n)?.f_reshape([1, m, m, d])?.f_permute([0, 3, 1, 2])?;
    let out = match how {
        Interpolation::Official => {
            let s = (g as f64 + 0.1) / m as f64;
            // F.interpolate: out = floor(in * scale), and the kernel maps with 1/scale.
            let o = (m as f64 * s).floor() as i64;
            grid.f_upsample_bicubic2d([o, o], false, s, s)?
        }
        Interpolation::HuggingFace => grid.f_upsample_bicubic2d([g, g], false, None::<f64>, None::<f64>)?,
    };
    let o = out.size()[2];
    if o != g {
        return Err(PolicyError::Input(format!("interpolated grid is {o}, expected {g}")));
    }
    let out = out.f_permute([0, 2, 3, 1])?.f_reshape([1, g * g, d])?;
    Ok(Tensor::f_cat(&[cls, out], 1)?)
}

struct Block {
    norm1: (Tensor, Tensor),
    qkv: (Tensor, Tensor),
    proj: (Tensor, Tensor),
    /// The layer scales; None where `to` folded them into the product before.
    ls1: Option<Tensor>,
    norm2: (Tensor, Tensor),
    fc1: (Tensor, Tensor),
    fc2: (Tensor, Tensor),
    ls2: Option<Tensor>,
}

/// The frozen encoder, ready to run.
pub struct Encoder {
    pub config: EncoderConfig,
    pub interpolation: Interpolation,
    /// The canonical weights (official names), as loaded.
    weights: BTreeMap<String, Tensor>,
    cls: Tensor,
    pos: Tensor,
    patch: (Tensor, Tensor),
    blocks: Vec<Block>,
    norm: (Tensor, Tensor),
    device: Device,
    kind: Kind,
    /// Ground truth stands in for it: it refuses images (`TRUTH_ONLY`).
    truth: bool,
}

/// Whether the encoder runs bf16 on a CPU, where its attention is two
/// products around a softmax and its scales are folded into the weights.
fn splits_attention(kind: Kind, device: Device) -> bool {
    kind == Kind::BFloat16 && device == Device::Cpu
}

/// Reads a weights file into named tensors (safetensors; `.pth`/`.pt` through
/// libtorch where it can read them).
pub fn read_tensors(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let err = |e: tch::TchError| PolicyError::Read { file: path.to_path_buf(), reason: e.to_string() };
    if !path.is_file() {
        return Err(PolicyError::Read { file: path.to_path_buf(), reason: "no such file".into() });
    }
    match path.extension().and_then(|e| e.to_str()) {
        // libtorch reads tensors saved by tch or TorchScript, not Python's
        // pickled `torch.save(state_dict)`: say how to convert those.
        Some("pth" | "pt" | "bin") => Tensor::loadz_multi(path).or_else(|_| Tensor::load_multi(path)).map_err(|e| PolicyError::Read {
            file: path.to_path_buf(),
            reason: format!(
                "libtorch cannot read this PyTorch pickle ({}); convert it once with `python scripts/reference/pth_to_safetensors.py {} OUT.safetensors` and use OUT.safetensors",
                e.to_string().lines().next().unwrap_or("").chars().take(120).collect::<String>(),
                path.display()
            ),
        }),
        _ => Tensor::read_safetensors(path).map_err(err),
    }
}

fn shape_ok(file: &Path, name: &str, t: &Tensor, expected: &[i64]) -> Result<()> {
    if t.kind() != Kind::Float {
        return Err(PolicyError::Dtype { file: file.to_path_buf(), name: name.to_string(), found: format!("{:?}", t.kind()) });
    }
    if t.size() != expected {
        return Err(PolicyError::Shape { file: file.to_path_buf(), name: name.to_string(), found: t.size(), expected: expected.to_vec() });
    }
    Ok(())
}

/// Deterministic uniform values in [-1, 1) from a seed and a tensor name:
/// ChaCha8 seeded with `seed`, on the stream given by the FNV-1a hash of the
/// name, 24 high bits of each `u32` per value. Exact on every machine and
/// independent of tensor order and of `rand`'s distribution code.
pub fn seeded_uniform(seed: u64, name: &str, n: usize) -> Vec<f32> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(h);
    (0..n).map(|_| ((rng.next_u32() >> 8) as f32) * (2.0 / 16_777_216.0) - 1.0).collect()
}

impl Encoder {
    /// Loads weights in official or Hugging Face names. With `config` the
    /// shapes are checked against it; without, it is read off the weights
    /// (heads = dim / 64 as in every DINOv2, input 224).
    pub fn load(path: &Path, config: Option<EncoderConfig>, device: Device) -> Result<Encoder> {
        let raw = read_tensors(path)?;
        let first = raw.first().map(|(n, _)| n.clone()).unwrap_or_default();
        let mut whole: BTreeMap<String, Tensor> = BTreeMap::new();
        let mut parts: BTreeMap<String, [Option<Tensor>; 3]> = BTreeMap::new();
        let mut source = None;
        for (name, t) in raw {
            let Some((src, c)) = names::canonical(&name) else { continue };
            if c.name == "pos_embed" || source.is_none() {
                source = Some(src);
            }
            let t = super::checkpoint::float32_or(path, &name, t)?;
            match c.part {
                Part::Whole => {
                    whole.insert(c.name, t);
                }
                Part::Qkv(j) => parts.entry(c.name).or_default()[j] = Some(t),
            }
        }
        let Some(source) = source else {
            return Err(PolicyError::UnknownNames { file: path.to_path_buf(), first });
        };
        for (name, [q, k, v]) in parts {
            match (q, k, v) {
                (Some(q), Some(k), Some(v)) => {
                    whole.insert(name, Tensor::f_cat(&[q, k, v], 0)?);
                }
                _ => return Err(PolicyError::Missing { file: path.to_path_buf(), name: format!("{name} (query, key or value part)") }),
            }
        }
        let config = match config {
            Some(c) => c,
            None => infer_config(path, &whole)?,
        };
        Self::from_weights(path, whole, config, source.into(), device)
    }

    /// A synthetic encoder: weights drawn by [`seeded_uniform`] (so the same
    /// on every machine), scaled like a trained ViT: linear and conv weights
    /// U(-1,1)/sqrt(fan_in), biases 0.01 U, LayerNorm weight 1 and bias 0,
    /// LayerScale 0.1, CLS and position embeddings 0.02 U.
    pub fn synthetic(seed: u64, config: EncoderConfig, device: Device) -> Result<Encoder> {
        config.check()?;
        let mut w = BTreeMap::new();
        for (name, shape) in config.expected() {
            let n: i64 = shape.iter().product();
            let t = if name.ends_with("norm1.weight") || name.ends_with("norm2.weight") || name == "norm.weight" {
                Tensor::ones(&shape, (Kind::Float, Device::Cpu))
            } else if name.contains("norm") && name.ends_with(".bias") {
                Tensor::zeros(&shape, (Kind::Float, Device::Cpu))
            } else if name.ends_with("gamma") {
                Tensor::full(&shape, 0.1, (Kind::Float, Device::Cpu))
            } else {
                let scale = if name.ends_with(".weight") {
                    1.0 / (shape[1..].iter().product::<i64>() as f32).sqrt()
                } else if name.ends_with(".bias") {
                    0.01
                } else {
                    0.02
                };
                let v: Vec<f32> = seeded_uniform(seed, &name, n as usize).into_iter().map(|x| x * scale).collect();
                Tensor::from_slice(&v).reshape(&shape)
            };
            w.insert(name, t);
        }
        Self::from_weights(Path::new("(synthetic)"), w, config, Interpolation::Official, device)
    }

    /// Builds from a source (synthetic seed or file).
    pub fn from_source(src: &EncoderSource, base: &Path, device: Device) -> Result<Encoder> {
        match src {
            EncoderSource::Synthetic { seed, config } => Self::synthetic(*seed, *config, device),
            EncoderSource::File { path, config } => Self::load(&base.join(path), *config, device),
            EncoderSource::Truth { config, .. } => {
                config.check()?;
                // Its shape alone: no blocks to run, and images are refused.
                let mut e = Self::synthetic(0, EncoderConfig { depth: 0, ..*config }, device)?;
                e.config = *config;
                e.truth = true;
                Ok(e)
            }
        }
    }

    fn from_weights(file: &Path, mut w: BTreeMap<String, Tensor>, config: EncoderConfig, interpolation: Interpolation, device: Device) -> Result<Encoder> {
        config.check()?;
        let expected = config.expected();
        for (name, shape) in &expected {
            match w.get(name) {
                None => return Err(PolicyError::Missing { file: file.to_path_buf(), name: name.clone() }),
                Some(t) => {
                    shape_ok(file, name, t, shape)?;
                    super::checkpoint::finite_or(file, name, t)?;
                }
            }
        }
        // Keep only what the model uses (the names file may hold more).
        w.retain(|k, _| expected.iter().any(|(n, _)| n == k));
        let get = |n: &str| -> Tensor { w.get(n).map(|t| t.to_device(device)).unwrap_or_else(|| Tensor::zeros([1], (Kind::Float, device))) };
        let pair = |p: &str| (get(&format!("{p}.weight")), get(&format!("{p}.bias")));
        let pos = interpolate_pos(&get("pos_embed"), config.patches_per_side(), interpolation)?;
        let blocks = (0..config.depth)
            .map(|i| {
                let b = |s: &str| format!("blocks.{i}.{s}");
                Block { norm1: pair(&b("norm1")), qkv: pair(&b("attn.qkv")), proj: pair(&b("attn.proj")), ls1: Some(get(&b("ls1.gamma"))), norm2: pair(&b("norm2")), fc1: pair(&b("mlp.fc1")), fc2: pair(&b("mlp.fc2")), ls2: Some(get(&b("ls2.gamma"))) }
            })
            .collect();
        Ok(Encoder { config, interpolation, cls: get("cls_token"), pos, patch: pair("patch_embed.proj"), blocks, norm: pair("norm"), weights: w, device, kind: Kind::Float, truth: false })
    }

    /// A copy computing in `kind` (Float or BFloat16) on `device`.
    pub fn to(&self, device: Device, kind: Kind) -> Encoder {
        let c = |t: &Tensor| t.to_device(device).to_kind(kind);
        let p = |t: &(Tensor, Tensor)| (c(&t.0), c(&t.1));
        let split = splits_attention(kind, device);
        let block = |b: &Block| {
            let (Some(ls1), Some(ls2), true) = (&b.ls1, &b.ls2, split) else {
                return Block { norm1: p(&b.norm1), qkv: p(&b.qkv), proj: p(&b.proj), ls1: b.ls1.as_ref().map(c), norm2: p(&b.norm2), fc1: p(&b.fc1), fc2: p(&b.fc2), ls2: b.ls2.as_ref().map(c) };
            };
            // bf16 on a CPU: attention's 1/sqrt(head width) folded into the
            // query rows of qkv, and each layer scale into the product before
            // it (in f32, then rounded once), so that no pass over the tokens
            // only multiplies.
            let _g = tch::no_grad_guard();
            let dim = self.config.dim;
            let scale = 1.0 / ((dim / self.config.heads) as f64).sqrt();
            let f = |t: &Tensor| t.to_kind(Kind::Float);
            let q_rows = Tensor::cat(&[Tensor::full([dim], scale, (Kind::Float, b.qkv.1.device())), Tensor::ones([2 * dim], (Kind::Float, b.qkv.1.device()))], 0);
            let qkv = (f(&b.qkv.0) * q_rows.unsqueeze(1), f(&b.qkv.1) * &q_rows);
            let proj = (f(&b.proj.0) * f(ls1).unsqueeze(1), f(&b.proj.1) * f(ls1));
            let fc2 = (f(&b.fc2.0) * f(ls2).unsqueeze(1), f(&b.fc2.1) * f(ls2));
            Block { norm1: p(&b.norm1), qkv: p(&qkv), proj: p(&proj), ls1: None, norm2: p(&b.norm2), fc1: p(&b.fc1), fc2: p(&fc2), ls2: None }
        };
        Encoder {
            config: self.config,
            interpolation: self.interpolation,
            weights: self.weights.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect(),
            cls: c(&self.cls),
            pos: c(&self.pos),
            patch: p(&self.patch),
            blocks: self.blocks.iter().map(block).collect(),
            norm: p(&self.norm),
            device,
            kind,
            truth: self.truth,
        }
    }

    pub fn device(&self) -> Device {
        self.device
    }
    pub fn interpolation_name(&self) -> &'static str {
        match self.interpolation {
            Interpolation::Official => "official names, official interpolation",
            Interpolation::HuggingFace => "Hugging Face names, Hugging Face interpolation",
        }
    }
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// Ground truth stands in for this encoder (`EncoderSource::Truth`).
    pub fn is_truth(&self) -> bool {
        self.truth
    }

    /// The canonical weights (official names), e.g. to save a synthetic encoder.
    pub fn weights(&self) -> &BTreeMap<String, Tensor> {
        &self.weights
    }

    pub fn parameter_count(&self) -> i64 {
        self.weights.values().map(|t| t.numel() as i64).sum()
    }

    /// Writes the weights in official names (safetensors).
    pub fn save(&self, path: &Path) -> Result<()> {
        let v: Vec<(&str, &Tensor)> = self.weights.iter().map(|(k, t)| (k.as_str(), t)).collect();
        crate::atomic::write_with(path, |tmp| Tensor::write_safetensors(&v, tmp)).map_err(|e| PolicyError::Write { file: path.to_path_buf(), reason: e.to_string() })
    }

    /// Normalised images [B, 3, image, image] -> tokens [B, tokens, dim] (float32 out).
    // `t += ..` on a Tensor adds in place; the residual sums stay out of place.
    #[allow(clippy::assign_op_pattern)]
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.truth {
            return Err(PolicyError::Input(TRUTH_ONLY.into()));
        }
        let c = self.config;
        let s = x.size();
        if s.len() != 4 || s[1] != 3 || s[2] != c.image || s[3] != c.image {
            return Err(PolicyError::Input(format!("encoder input has shape {s:?}, expected [B, 3, {}, {}]", c.image, c.image)));
        }
        let _g = tch::no_grad_guard();
        let x = x.to_device(self.device).to_kind(self.kind);
        let b = s[0];
        // bf16 on the CPU: the patches as one product (the bf16 convolution
        // is slower, 1.07 against 0.61 ms at one thread), and attention as two products
        // around a softmax (libtorch's bf16 flash attention for CPUs runs at a
        // fifth of the product's rate: 2.8 against 1.1 ms a block at one thread). f32
        // keeps libtorch's own, which are faster there.
        let split = splits_attention(self.kind, self.device);
        let t = if split {
            let g = c.image / c.patch;
            let patches = x.reshape([b, 3, g, c.patch, g, c.patch]).permute([0, 2, 4, 1, 3, 5]).reshape([b, g * g, 3 * c.patch * c.patch]);
            patches.linear(&self.patch.0.reshape([c.dim, -1]), Some(&self.patch.1))
        } else {
            x.conv2d(&self.patch.0, Some(&self.patch.1), [c.patch, c.patch], [0, 0], [1, 1], 1).flatten(2, 3).transpose(1, 2)
        };
        let mut t = Tensor::cat(&[self.cls.expand([b, 1, c.dim], false), t], 1) + &self.pos;
        let (n, h, hd) = (c.tokens(), c.heads, c.dim / c.heads);
        for blk in &self.blocks {
            let y = t.layer_norm([c.dim], Some(&blk.norm1.0), Some(&blk.norm1.1), LN_EPS, false);
            let qkv = y.linear(&blk.qkv.0, Some(&blk.qkv.1)).reshape([b, n, 3, h, hd]).permute([2, 0, 3, 1, 4]);
            let a = if split {
                // The query rows come scaled (`to`).
                qkv.get(0).matmul(&qkv.get(1).transpose(-1, -2)).softmax(-1, self.kind).matmul(&qkv.get(2))
            } else {
                Tensor::scaled_dot_product_attention::<Tensor>(&qkv.get(0), &qkv.get(1), &qkv.get(2), None, 0.0, false, None, false)
            };
            let a = a.transpose(1, 2).reshape([b, n, c.dim]).linear(&blk.proj.0, Some(&blk.proj.1));
            t = match &blk.ls1 {
                Some(ls) => t + a * ls,
                None => t + a,
            };
            let y = t.layer_norm([c.dim], Some(&blk.norm2.0), Some(&blk.norm2.1), LN_EPS, false);
            let y = y.linear(&blk.fc1.0, Some(&blk.fc1.1)).gelu("none").linear(&blk.fc2.0, Some(&blk.fc2.1));
            t = match &blk.ls2 {
                Some(ls) => t + y * ls,
                None => t + y,
            };
        }
        Ok(t.layer_norm([c.dim], Some(&self.norm.0), Some(&self.norm.1), LN_EPS, false).to_kind(Kind::Float))
    }

    /// Encodes RGB images (any size: short side resized, centre-cropped).
    pub fn encode_images(&self, images: &[image::RgbImage]) -> Result<Tensor> {
        let xs: Vec<Tensor> = images.iter().map(|i| preprocess(i, self.config.image)).collect();
        if xs.is_empty() {
            return Err(PolicyError::Input("no images to encode".into()));
        }
        self.forward(&Tensor::stack(&xs, 0))
    }
}

fn infer_config(path: &Path, w: &BTreeMap<String, Tensor>) -> Result<EncoderConfig> {
    let size = |n: &str| w.get(n).map(|t| t.size()).ok_or_else(|| PolicyError::Missing { file: path.to_path_buf(), name: n.to_string() });
    let cls = size("cls_token")?;
    let dim = *cls.last().unwrap_or(&0);
    let pos = size("pos_embed")?;
    let grid = ((pos.get(1).copied().unwrap_or(1) - 1) as f64).sqrt().round() as i64;
    let patch = size("patch_embed.proj.weight")?.last().copied().unwrap_or(14);
    let mlp = size("blocks.0.mlp.fc1.weight")?.first().copied().unwrap_or(4 * dim);
    let depth = (0..).take_while(|i| w.contains_key(&format!("blocks.{i}.attn.qkv.weight"))).count() as i64;
    let heads = (dim / 64).max(1);
    Ok(EncoderConfig { dim, depth, heads, mlp, patch, image: 224, grid })
}

/// RGB image -> normalised float tensor [3, side, side]: the short side is
/// resized to `side` (bicubic with antialiasing, as torchvision's Resize,
/// in 8 bits as its PIL path: libtorch's uint8 kernel on the channels-last
/// pixels, 6 to 7 times faster than the same in floats, within one or two
/// levels of it), then the centre is cropped and normalised.
pub fn preprocess(img: &image::RgbImage, side: i64) -> Tensor {
    let (w, h) = img.dimensions();
    let (w, h) = (w as i64, h as i64);
    if w == 0 || h == 0 {
        return Tensor::zeros([3, side, side], (Kind::Float, Device::Cpu));
    }
    let _g = tch::no_grad_guard();
    // [1, 3, h, w] viewing the interleaved pixels (channels last): no copy.
    let x = Tensor::from_slice(img.as_raw()).reshape([1, h, w, 3]).permute([0, 3, 1, 2]);
    let x = if (w, h) == (side, side) {
        x
    } else {
        let s = side as f64 / w.min(h) as f64;
        let (nw, nh) = (((w as f64 * s).round() as i64).max(side), ((h as f64 * s).round() as i64).max(side));
        x.internal_upsample_bicubic2d_aa([nh, nw], false, None::<f64>, None::<f64>).narrow(2, (nh - side) / 2, side).narrow(3, (nw - side) / 2, side)
    };
    // (x / 255 - mean) / std as one multiply-add per value.
    let scale: Vec<f32> = IMAGENET_STD.iter().map(|s| 1.0 / (255.0 * s)).collect();
    let shift: Vec<f32> = IMAGENET_MEAN.iter().zip(IMAGENET_STD).map(|(m, s)| -m / s).collect();
    let y = x.to_kind(Kind::Float) * Tensor::from_slice(&scale).reshape([1, 3, 1, 1]) + Tensor::from_slice(&shift).reshape([1, 3, 1, 1]);
    y.squeeze_dim(0).contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
    }

    fn io() -> BTreeMap<String, Tensor> {
        Tensor::read_safetensors(fixture("encoder_io.safetensors")).unwrap().into_iter().collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        assert_eq!(a.size(), b.size());
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn vit_s14_costs_12_25_gflop_a_frame() {
        // 256 patches x 588 x 384 x 2, and 12 blocks of four linear layers
        // and attention's two products over 257 tokens.
        assert_eq!(EncoderConfig::VITS14.flops(), 12_247_123_968.0);
    }

    #[test]
    fn official_weights_match_pytorch() {
        let e = Encoder::load(&fixture("encoder_official.safetensors"), Some(EncoderConfig::TINY), Device::Cpu).unwrap();
        assert_eq!(e.interpolation, Interpolation::Official);
        let io = io();
        let d = max_diff(&e.forward(&io["images"]).unwrap(), &io["tokens_official"]);
        assert!(d < 1e-4, "max diff {d}");
    }

    #[test]
    fn hugging_face_weights_match_pytorch_with_their_interpolation() {
        let e = Encoder::load(&fixture("encoder_hf.safetensors"), Some(EncoderConfig::TINY), Device::Cpu).unwrap();
        assert_eq!(e.interpolation, Interpolation::HuggingFace);
        let io = io();
        let t = e.forward(&io["images"]).unwrap();
        assert!(max_diff(&t, &io["tokens_hf"]) < 1e-4);
        // The two interpolations differ, so the test above can tell them apart.
        assert!(max_diff(&t, &io["tokens_official"]) > 1e-4);
    }

    #[test]
    fn same_weights_same_tokens_under_either_name_set() {
        let a = Encoder::load(&fixture("encoder_official.safetensors"), Some(EncoderConfig::TINY), Device::Cpu).unwrap();
        let mut b = Encoder::load(&fixture("encoder_hf.safetensors"), Some(EncoderConfig::TINY), Device::Cpu).unwrap();
        for (k, v) in a.weights() {
            assert_eq!(max_diff(v, &b.weights()[k]), 0.0, "{k}");
        }
        // Interpolate the HF-named weights the official way: identical tokens.
        b.pos = interpolate_pos(&b.weights["pos_embed"], 4, Interpolation::Official).unwrap();
        let x = io()["images"].shallow_clone();
        assert_eq!(max_diff(&a.forward(&x).unwrap(), &b.forward(&x).unwrap()), 0.0);
    }

    #[test]
    fn newer_transformers_names_and_prefix_load_the_same_weights() {
        // q_proj/k_proj/v_proj/o_proj as current `transformers` writes them, under `dinov2.`.
        let src: Vec<(String, Tensor)> = Tensor::read_safetensors(fixture("encoder_hf.safetensors")).unwrap();
        let renamed: Vec<(String, Tensor)> = src
            .iter()
            .map(|(k, t)| {
                let k = k.replace("attention.attention.query", "attention.q_proj").replace("attention.attention.key", "attention.k_proj").replace("attention.attention.value", "attention.v_proj").replace("attention.output.dense", "attention.o_proj");
                (format!("dinov2.{k}"), t.shallow_clone())
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("new.safetensors");
        Tensor::write_safetensors(&renamed, &p).unwrap();
        let a = Encoder::load(&p, Some(EncoderConfig::TINY), Device::Cpu).unwrap();
        let b = Encoder::load(&fixture("encoder_hf.safetensors"), Some(EncoderConfig::TINY), Device::Cpu).unwrap();
        let x = io()["images"].shallow_clone();
        assert_eq!(max_diff(&a.forward(&x).unwrap(), &b.forward(&x).unwrap()), 0.0);
        assert_eq!(a.interpolation, Interpolation::HuggingFace);
    }

    #[test]
    fn a_python_pickle_gets_the_conversion_hint() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.pth");
        std::fs::write(&p, b"PK\x03\x04 not a libtorch archive").unwrap();
        let e = Encoder::load(&p, None, Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("w.pth") && e.contains("pth_to_safetensors.py"), "{e}");
    }

    #[test]
    fn interpolation_37_to_16_matches_pytorch() {
        let io = io();
        let o = interpolate_pos(&io["pos37"], 16, Interpolation::Official).unwrap();
        let h = interpolate_pos(&io["pos37"], 16, Interpolation::HuggingFace).unwrap();
        assert!(max_diff(&o, &io["pos16_official"]) < 1e-5);
        assert!(max_diff(&h, &io["pos16_hf"]) < 1e-5);
        assert!(max_diff(&o, &h) > 1e-4);
    }

    #[test]
    fn parameter_count_of_vits14_is_dinov2_small() {
        assert_eq!(EncoderConfig::VITS14.parameter_count(), 22_056_576);
        assert_eq!(EncoderConfig::VITS14.tokens(), 257);
        let e = Encoder::synthetic(7, EncoderConfig::VITS14, Device::Cpu).unwrap();
        assert_eq!(e.parameter_count(), 22_056_576);
    }

    #[test]
    fn the_bf16_encoder_with_its_folded_scales_gives_the_f32_tokens() {
        if !crate::policy::engine::cpu_has_bf16() {
            eprintln!("skipped: this CPU has no native bf16");
            return;
        }
        let e = Encoder::synthetic(3, EncoderConfig::TINY, Device::Cpu).unwrap();
        let _g = tch::no_grad_guard();
        // Layer scales away from 1, so that folding them matters.
        let mut e = e;
        for b in &mut e.blocks {
            b.ls1 = b.ls1.as_ref().map(|t| t.rand_like() + 0.5);
            b.ls2 = b.ls2.as_ref().map(|t| t.rand_like() * 2.0);
        }
        let x = Tensor::randn([2, 3, 56, 56], (Kind::Float, Device::Cpu));
        let (a, b) = (e.forward(&x).unwrap(), e.to(Device::Cpu, Kind::BFloat16).forward(&x).unwrap());
        // bf16 keeps 8 bits of mantissa: every token within a few parts in a hundred.
        let cos = Tensor::cosine_similarity(&a, &b, -1, 1e-8).min().double_value(&[]);
        assert!(cos > 0.995, "worst token's cosine {cos}");
        let rel = ((&a - &b).norm() / a.norm()).double_value(&[]);
        assert!(rel < 0.03, "relative error {rel}");
    }

    #[test]
    fn synthetic_is_a_pure_function_of_its_seed() {
        // Pinned values: the generator must never change (shipped policies
        // are trained on its features).
        let v = seeded_uniform(1, "cls_token", 3);
        let again = seeded_uniform(1, "cls_token", 3);
        assert_eq!(v, again);
        assert_ne!(v, seeded_uniform(2, "cls_token", 3));
        assert_ne!(v, seeded_uniform(1, "pos_embed", 3));
        assert!(v.iter().all(|x| (-1.0..1.0).contains(x)));
        let a = Encoder::synthetic(3, EncoderConfig::TINY, Device::Cpu).unwrap();
        let b = Encoder::synthetic(3, EncoderConfig::TINY, Device::Cpu).unwrap();
        let x = Tensor::from_slice(&seeded_uniform(9, "x", 2 * 3 * 56 * 56)).reshape([2, 3, 56, 56]);
        assert_eq!(max_diff(&a.forward(&x).unwrap(), &b.forward(&x).unwrap()), 0.0);
        assert_eq!(a.forward(&x).unwrap().size(), vec![2, 17, 32]);
    }

    #[test]
    fn synthetic_generator_values_are_pinned() {
        let v = seeded_uniform(1, "cls_token", 2);
        let pinned = PINNED;
        assert_eq!(v, pinned, "the synthetic encoder's generator changed");
    }
    const PINNED: [f32; 2] = [0.6734712, -0.139961];

    #[test]
    fn bad_weights_give_one_error_naming_the_tensor_or_file() {
        let dir = tempfile::tempdir().unwrap();
        let src: Vec<(String, Tensor)> = Tensor::read_safetensors(fixture("encoder_official.safetensors")).unwrap();
        let write = |name: &str, f: &dyn Fn(&str, &Tensor) -> Option<Tensor>| {
            let v: Vec<(String, Tensor)> = src.iter().filter_map(|(k, t)| f(k, t).map(|t| (k.clone(), t))).collect();
            let p = dir.path().join(name);
            Tensor::write_safetensors(&v, &p).unwrap();
            p
        };
        let missing = write("missing.safetensors", &|k, t| (k != "blocks.1.mlp.fc2.bias").then(|| t.shallow_clone()));
        let e = Encoder::load(&missing, Some(EncoderConfig::TINY), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("blocks.1.mlp.fc2.bias") && e.contains("missing"), "{e}");
        let shape = write("shape.safetensors", &|k, t| Some(if k == "norm.weight" { Tensor::ones([7], (Kind::Float, Device::Cpu)) } else { t.shallow_clone() }));
        let e = Encoder::load(&shape, Some(EncoderConfig::TINY), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("norm.weight") && e.contains("shape"), "{e}");
        // float16 loads into float32; integers are no weights.
        let half = write("half.safetensors", &|k, t| Some(if k == "norm.bias" { t.to_kind(Kind::Half) } else { t.shallow_clone() }));
        assert!(Encoder::load(&half, Some(EncoderConfig::TINY), Device::Cpu).is_ok());
        let dtype = write("dtype.safetensors", &|k, t| Some(if k == "norm.bias" { t.to_kind(Kind::Int) } else { t.shallow_clone() }));
        let e = Encoder::load(&dtype, Some(EncoderConfig::TINY), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("norm.bias") && e.contains("float32, float16 or bfloat16"), "{e}");
        let bytes = std::fs::read(fixture("encoder_official.safetensors")).unwrap();
        let cut = dir.path().join("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = Encoder::load(&cut, None, Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("cut.safetensors") && e.contains("truncated"), "{e}");
    }

    #[test]
    fn preprocess_resizes_short_side_and_normalises() {
        let img = image::RgbImage::from_pixel(300, 200, image::Rgb([124, 116, 104]));
        let t = preprocess(&img, 56);
        assert_eq!(t.size(), vec![3, 56, 56]);
        // ImageNet mean colour maps to about zero.
        assert!(t.abs().max().double_value(&[]) < 0.01);
        // A left-to-right ramp keeps its centre after the crop.
        let ramp = image::RgbImage::from_fn(200, 100, |x, _| image::Rgb([x as u8, x as u8, x as u8]));
        let t = preprocess(&ramp, 50);
        let centre = t.get(0).get(25).get(25).double_value(&[]) * 0.229 + 0.485;
        assert!((centre - 100.0 / 255.0).abs() < 0.02, "{centre}");
    }
}
