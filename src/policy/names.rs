//! Weight names. The encoder's module paths are the official
//! `facebookresearch/dinov2` names; [`canonical`] is the one place that maps
//! any other spelling (Hugging Face `Dinov2Model`, old and new `transformers`)
//! onto them.

/// Where a source tensor goes in the canonical (official) layout.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Canonical {
    pub name: String,
    pub part: Part,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// The whole tensor.
    Whole,
    /// One third of the fused `attn.qkv` tensor: 0 query, 1 key, 2 value.
    Qkv(usize),
}

/// Which spelling a weights file uses; it also decides how the position
/// embeddings are interpolated (each source's own way).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NameSource {
    Official,
    HuggingFace,
}

impl std::fmt::Display for NameSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            NameSource::Official => "official",
            NameSource::HuggingFace => "hugging-face",
        })
    }
}

/// Maps one source name to its canonical place, or `None` for a tensor the
/// encoder does not use (classifier heads, register tokens of other models).
pub fn canonical(name: &str) -> Option<(NameSource, Canonical)> {
    let whole = |s: &str| Canonical { name: s.to_string(), part: Part::Whole };
    // Prefixes that wrap the same model: HF task models, distillation copies.
    let name = name.strip_prefix("dinov2.").or_else(|| name.strip_prefix("backbone.")).unwrap_or(name);
    let official = ["cls_token", "pos_embed", "mask_token", "norm.weight", "norm.bias", "patch_embed.proj.weight", "patch_embed.proj.bias"];
    if official.contains(&name) {
        return Some((NameSource::Official, whole(name)));
    }
    if let Some(rest) = name.strip_prefix("blocks.") {
        let (i, tail) = rest.split_once('.')?;
        i.parse::<usize>().ok()?;
        let known = ["norm1.", "attn.qkv.", "attn.proj.", "norm2.", "mlp.fc1.", "mlp.fc2."];
        let ok = known.iter().any(|k| tail.strip_prefix(k).is_some_and(|p| p == "weight" || p == "bias")) || tail == "ls1.gamma" || tail == "ls2.gamma";
        return ok.then(|| (NameSource::Official, whole(name)));
    }
    let hf = |s: &str| Some((NameSource::HuggingFace, whole(s)));
    match name {
        "embeddings.cls_token" => return hf("cls_token"),
        "embeddings.mask_token" => return hf("mask_token"),
        "embeddings.position_embeddings" => return hf("pos_embed"),
        "embeddings.patch_embeddings.projection.weight" => return hf("patch_embed.proj.weight"),
        "embeddings.patch_embeddings.projection.bias" => return hf("patch_embed.proj.bias"),
        "layernorm.weight" => return hf("norm.weight"),
        "layernorm.bias" => return hf("norm.bias"),
        _ => {}
    }
    let rest = name.strip_prefix("encoder.layer.")?;
    let (i, tail) = rest.split_once('.')?;
    let i: usize = i.parse().ok()?;
    let (module, kind) = tail.rsplit_once('.')?;
    if kind != "weight" && kind != "bias" && kind != "lambda1" {
        return None;
    }
    let b = |s: &str| format!("blocks.{i}.{s}");
    let qkv = |j: usize| Canonical { name: b(&format!("attn.qkv.{kind}")), part: Part::Qkv(j) };
    let c = match (module, kind) {
        // transformers <= 4.x and the hub's model.safetensors
        ("attention.attention.query", _) | ("attention.q_proj", _) => qkv(0),
        ("attention.attention.key", _) | ("attention.k_proj", _) => qkv(1),
        ("attention.attention.value", _) | ("attention.v_proj", _) => qkv(2),
        ("attention.output.dense", _) | ("attention.o_proj", _) => whole(&b(&format!("attn.proj.{kind}"))),
        ("layer_scale1", "lambda1") => whole(&b("ls1.gamma")),
        ("layer_scale2", "lambda1") => whole(&b("ls2.gamma")),
        ("norm1" | "norm2" | "mlp.fc1" | "mlp.fc2", "weight" | "bias") => whole(&b(&format!("{module}.{kind}"))),
        _ => return None,
    };
    Some((NameSource::HuggingFace, c))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(n: &str) -> (NameSource, String, Part) {
        let (s, c) = canonical(n).unwrap_or_else(|| panic!("{n} unmapped"));
        (s, c.name, c.part)
    }

    #[test]
    fn official_names_map_to_themselves() {
        for n in ["cls_token", "pos_embed", "blocks.11.attn.qkv.weight", "blocks.3.ls2.gamma", "norm.bias", "patch_embed.proj.weight"] {
            assert_eq!(c(n), (NameSource::Official, n.to_string(), Part::Whole));
        }
        assert!(canonical("blocks.x.attn.qkv.weight").is_none());
        assert!(canonical("head.weight").is_none());
    }

    #[test]
    fn hugging_face_names_old_and_new_map_to_official() {
        assert_eq!(c("embeddings.position_embeddings").1, "pos_embed");
        assert_eq!(c("encoder.layer.4.attention.attention.key.bias"), (NameSource::HuggingFace, "blocks.4.attn.qkv.bias".into(), Part::Qkv(1)));
        assert_eq!(c("encoder.layer.4.attention.v_proj.weight").2, Part::Qkv(2));
        assert_eq!(c("encoder.layer.0.attention.output.dense.weight").1, "blocks.0.attn.proj.weight");
        assert_eq!(c("encoder.layer.0.attention.o_proj.bias").1, "blocks.0.attn.proj.bias");
        assert_eq!(c("encoder.layer.2.layer_scale1.lambda1").1, "blocks.2.ls1.gamma");
        assert_eq!(c("encoder.layer.2.mlp.fc2.weight").1, "blocks.2.mlp.fc2.weight");
        assert_eq!(c("dinov2.layernorm.weight").1, "norm.weight");
        assert!(canonical("classifier.weight").is_none());
    }
}
