//! Published-weight loading for the CLIP text encoder: a tiny `CLIPTextModelWithProjection` and
//! CLIP-style BPE tokenizer made by `transformers` itself (fixture and script:
//! `tests/fixtures/tiny_clip`, `make_transformers_clip_fixture.py`) load into ours, which
//! tokenises as `CLIPTokenizer` did and computes what `transformers` computed.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use h2r_models::clip::{ClipText, ClipTextConfig, ClipTextModel};

/// This package's folder: cargo's `CARGO_MANIFEST_DIR` when it runs the test, else the one the
/// binary was built from (a binary built in another checkout sharing the target folder would
/// otherwise read that checkout's files).
fn manifest_dir() -> std::path::PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| env!("CARGO_MANIFEST_DIR").into(), std::path::PathBuf::from)
}

fn fixture() -> PathBuf {
    manifest_dir().join("tests/fixtures/tiny_clip")
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn transformers_clip_loads_tokenises_and_computes_what_transformers_computed() {
    let clip = ClipText::load(&fixture()).unwrap();
    // Every tensor of the file is read.
    let file = candle_core::safetensors::load(fixture().join("model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(clip.model.tensors_used, file.len(), "keys: {:?}", file.keys().collect::<Vec<_>>());
    assert_eq!(clip.model.embed_dim(), 16);

    let texts: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture().join("texts.json")).unwrap()).unwrap();
    let io = candle_core::safetensors::load(fixture().join("io.safetensors"), &Device::Cpu).unwrap();
    let list = texts["texts"].as_array().unwrap();
    assert!(list.len() >= 5);
    for (i, text) in list.iter().enumerate() {
        let text = text.as_str().unwrap();
        let want: Vec<u32> =
            texts["input_ids"][i].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        let ids = clip.tokenizer.encode(text);
        assert_eq!(ids, want, "{text:?}: our tokens against CLIPTokenizer's");

        let t = Tensor::from_vec(ids.clone(), (1, ids.len()), &Device::Cpu).unwrap();
        let out = clip.model.forward(&t).unwrap();
        let hidden = &io[&format!("{i}.last_hidden_state")];
        let d = max_diff(&out.last_hidden_state.squeeze(0).unwrap(), hidden);
        assert!(d <= 1e-4, "{text:?}: last_hidden_state differs by {d}");
        let emb = clip.embed(text).unwrap().squeeze(0).unwrap();
        let d = max_diff(&emb, &io[&format!("{i}.text_embeds")]);
        assert!(d <= 1e-4, "{text:?}: text_embeds differs by {d}");
        if i == 0 {
            let d = max_diff(&out.pooler_output.squeeze(0).unwrap(), &io["0.pooler_output"]);
            assert!(d <= 1e-4, "pooler_output differs by {d}");
        }
    }
    // Fifteen pieces of the canonical instruction would mean no merge was applied.
    assert!(clip.tokenizer.encode("push the box to the right").len() < 12);
    assert_eq!(clip.hash.len(), 16);
}

#[test]
fn older_configs_pool_the_highest_id_as_transformers_does() {
    // OpenAI's published configs say eos_token_id 2; transformers then pools at the highest id,
    // which is <|endoftext|>'s. The same vectors come out.
    let clip = ClipText::load(&fixture()).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture().join("config.json")).unwrap()).unwrap();
    let mut legacy = json.clone();
    legacy["eos_token_id"] = serde_json::json!(2);
    let cfg = ClipTextConfig::from_json(&legacy, "legacy").unwrap();
    let file = candle_core::safetensors::load(fixture().join("model.safetensors"), &Device::Cpu).unwrap();
    let old = ClipTextModel::from_tensors(&cfg, file, "legacy").unwrap();
    let ids = clip.tokenizer.encode("pick up the cube");
    assert_eq!(max_diff(&old.embed(&ids).unwrap(), &clip.model.embed(&ids).unwrap()), 0.0);
}

#[test]
fn mismatched_or_missing_files_get_an_error_naming_them() {
    let dir = tempfile_dir("clip_bad");
    for f in ["config.json", "vocab.json", "merges.txt", "model.safetensors"] {
        std::fs::copy(fixture().join(f), dir.join(f)).unwrap();
    }
    // One layer fewer in the config than in the file: the unread tensors are named.
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    cfg["num_hidden_layers"] = serde_json::json!(1);
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    let e = ClipText::load(&dir).unwrap_err().to_string();
    assert!(e.contains("model.safetensors") && e.contains("text_model.encoder.layers.1"), "{e}");
    // A wider config than the file: the tensor and both shapes are named.
    cfg["num_hidden_layers"] = serde_json::json!(2);
    cfg["hidden_size"] = serde_json::json!(64);
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    let e = ClipText::load(&dir).unwrap_err().to_string();
    assert!(e.contains("token_embedding") && e.contains("config.json makes it"), "{e}");
    // No weights, no folder, a vocabulary that is not CLIP's.
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    std::fs::copy(fixture().join("config.json"), dir.join("config.json")).unwrap();
    let e = ClipText::load(&dir).unwrap_err().to_string();
    assert!(e.contains("no model.safetensors"), "{e}");
    let e = ClipText::load(&dir.join("nowhere")).unwrap_err().to_string();
    assert!(e.contains("nowhere") && e.contains("no such folder"), "{e}");
    let vocab: HashMap<String, u32> = HashMap::from([("a".to_string(), 0)]);
    std::fs::write(dir.join("vocab.json"), serde_json::to_string(&vocab).unwrap()).unwrap();
    std::fs::copy(fixture().join("model.safetensors"), dir.join("model.safetensors")).unwrap();
    let e = ClipText::load(&dir).unwrap_err().to_string();
    assert!(e.contains("vocab.json") && e.contains("<|startoftext|>"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn tempfile_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("h2r_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_text_encoder_on_clip_trains_only_its_projection_and_refuses_other_files() {
    use h2r_models::text::{ClipTextSource, TextEncoder, TextEncoderConfig};
    use h2r_nn::{Kernels, VarStore};
    let (src, clip) = ClipTextSource::read(&fixture()).unwrap();
    let cfg = TextEncoderConfig { clip: Some(src.clone()), ..TextEncoderConfig::tiny() };
    let vs = VarStore::new(1, &Device::Cpu);
    let enc = TextEncoder::new(&cfg, Kernels::Fast, vs.var_builder()).unwrap();
    let mut names: Vec<String> = vs.named().into_iter().map(|(n, _)| n).collect();
    names.sort();
    assert_eq!(names, ["proj.bias", "proj.weight"]);
    let out = enc.encode_all(&["push the box to the right", "pick up the cube"]).unwrap();
    assert_eq!(out.dims(), &[2, 8]);
    // proj applied to CLIP's text_embeds.
    let want = enc.proj.forward(&clip.embed("pick up the cube").unwrap(), Kernels::Fast).unwrap();
    assert_eq!(max_diff(&out.get(1).unwrap(), &want.squeeze(0).unwrap()), 0.0);
    // The config round-trips through TOML with the source; presets without it are unchanged.
    let text = toml_like(&cfg);
    assert!(text.contains("\"hash\"") && text.contains(&src.hash));
    assert!(!toml_like(&TextEncoderConfig::tiny()).contains("clip"));
    // Another hash (other weights or tokenizer) is refused, naming the folder.
    let other = TextEncoderConfig { clip: Some(ClipTextSource { hash: "0000000000000000".into(), ..src }), ..cfg };
    let e = TextEncoder::new(&other, Kernels::Fast, VarStore::new(1, &Device::Cpu).var_builder()).unwrap_err();
    assert!(e.to_string().contains("tiny_clip") && e.to_string().contains("hash"), "{e}");
}

fn toml_like(cfg: &h2r_models::text::TextEncoderConfig) -> String {
    serde_json::to_string(cfg).unwrap()
}

fn vision_fixture() -> PathBuf {
    manifest_dir().join("tests/fixtures/tiny_clip_vision")
}

#[test]
fn transformers_clip_vision_loads_and_computes_what_transformers_computed() {
    use h2r_models::clip::ClipImage;
    let clip = ClipImage::load(&vision_fixture()).unwrap();
    let file = candle_core::safetensors::load(vision_fixture().join("model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(clip.model.tensors_used, file.len(), "keys: {:?}", file.keys().collect::<Vec<_>>());
    assert_eq!(clip.model.embed_dim(), 16);
    let io = candle_core::safetensors::load(vision_fixture().join("io.safetensors"), &Device::Cpu).unwrap();
    let out = clip.model.forward(&io["pixel_values"]).unwrap();
    for (name, ours) in [
        ("last_hidden_state", &out.last_hidden_state),
        ("pooler_output", &out.pooler_output),
        ("image_embeds", out.image_embeds.as_ref().unwrap()),
    ] {
        let d = max_diff(ours, &io[name]);
        assert!(d <= 1e-4, "{name} differs by {d}");
    }
    // Any frame size: resized on its shorter side, centre-cropped, normalised.
    let rgb = Tensor::rand(0f32, 1f32, (3, 3, 60, 106), &Device::Cpu).unwrap();
    let x = clip.model.preprocess(&rgb).unwrap();
    assert_eq!(x.dims(), &[3, 3, 32, 32]);
    assert_eq!(clip.model.embed(&rgb).unwrap().dims(), &[3, 16]);
    let e = clip.model.forward(&rgb).unwrap_err().to_string();
    assert!(e.contains("60×106") && e.contains("3×32×32"), "{e}");
    // A text file is not an image tower: the missing tensor is named.
    let e = ClipImage::load(&fixture()).unwrap_err().to_string();
    assert!(e.contains("vision_model.embeddings.class_embedding"), "{e}");
}
