//! The frozen text encoders end to end.
//!
//! * all-MiniLM-L6-v2 against `scripts/minilm_reference.json` (a float64 numpy forward pass,
//!   `scripts/minilm_reference.py`): token ids equal, cosine >= 1 - 1e-4. Needs the fetched model:
//!   the test runs `scripts/fetch_minilm.sh` when it is missing and, if that fails, FAILS under
//!   `CI=true` or `REQUIRE_MODEL=1` (what `make test` sets) and skips otherwise.
//! * A tiny random CLIP text tower (written by the test) against a naive f64 forward pass.
//! * Errors that name the missing file or tensor; the cache (memory and disk).

use fpvnet::testutil::gpu_available;
use fpvnet::text::{default_model_dir, TextEncoder, TextError, Tower};
use fpvnet::Device;
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

mod common;

const OPEN_THE_DRAWER: [u32; 5] = [101, 2330, 1996, 13065, 102];
/// The criterion for "open the drawer" (and the other reference sentences).
const MIN_COSINE: f64 = 1.0 - 1e-4;

fn model_required() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") || std::env::var("REQUIRE_MODEL").is_ok_and(|v| v == "1")
}

fn has_model(dir: &Path) -> bool {
    ["config.json", "model.safetensors", "tokenizer.json"].iter().all(|f| dir.join(f).is_file())
}

/// The MiniLM directory, fetched if needed; `None` means skip (only when not required).
fn minilm_dir() -> Option<PathBuf> {
    let dir = default_model_dir();
    if has_model(&dir) {
        return Some(dir);
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut why = format!("all-MiniLM-L6-v2 not found in {}", dir.display());
    if std::env::var_os("FPV_TEXT_MODEL").is_none() {
        match std::process::Command::new("bash").arg(root.join("scripts/fetch_minilm.sh")).status() {
            Ok(s) if s.success() => {
                let dir = default_model_dir();
                if has_model(&dir) {
                    return Some(dir);
                }
            }
            Ok(s) => why += &format!("; scripts/fetch_minilm.sh exited with {s}"),
            Err(e) => why += &format!("; could not run scripts/fetch_minilm.sh: {e}"),
        }
    }
    if model_required() {
        panic!("{why}. Run `make setup` (it runs scripts/fetch_minilm.sh) or set FPV_TEXT_MODEL.");
    }
    eprintln!("skipping: {why}. Run `make setup` to fetch it (CI=true or REQUIRE_MODEL=1 turns this into a failure).");
    None
}

fn cosine(a: &[f32], b: &[f64]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * y).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    dot / (na * nb)
}

struct Reference {
    text: String,
    ids: Vec<u32>,
    embedding: Vec<f64>,
}

fn reference() -> Vec<Reference> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/minilm_reference.json");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["entries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| Reference {
            text: e["text"].as_str().unwrap().to_string(),
            ids: e["token_ids"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect(),
            embedding: e["embedding"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect(),
        })
        .collect()
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpv-text-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn minilm_matches_the_numpy_reference() {
    let Some(dir) = minilm_dir() else { return };
    let t0 = std::time::Instant::now();
    let enc = TextEncoder::load(&dir).unwrap();
    let load = t0.elapsed();
    let mut times: Vec<_> = (0..5)
        .map(|_| {
            let t = std::time::Instant::now();
            enc.encode_uncached("open the drawer").unwrap();
            t.elapsed()
        })
        .collect();
    times.sort();
    eprintln!("MiniLM on the CPU: load {load:.2?}, one uncached encode (5 tokens) median {:.2?}", times[2]);
    assert_eq!(enc.dim(), 384);
    assert_eq!(enc.tokenize("open the drawer").unwrap(), OPEN_THE_DRAWER);
    let refs = reference();
    assert_eq!(refs[0].text, "open the drawer");
    assert_eq!(refs[0].ids, OPEN_THE_DRAWER, "the reference tokenizer disagrees with DESIGN.md");
    for r in &refs {
        assert_eq!(enc.tokenize(&r.text).unwrap(), r.ids, "token ids of {:?}", r.text);
        let e = enc.encode(&r.text).unwrap();
        assert_eq!(e.len(), 384);
        let norm: f64 = e.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "{:?}: norm {norm}", r.text);
        let c = cosine(&e, &r.embedding);
        let max_diff = e.iter().zip(&r.embedding).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        eprintln!("{:?}: cosine to the numpy reference 1 - {:.2e}, max |diff| {max_diff:.2e}", r.text, 1.0 - c);
        assert!(c >= MIN_COSINE, "{:?}: cosine {c} < {MIN_COSINE}", r.text);
    }
    // Different instructions give clearly different vectors (the check above could not tell a
    // constant output from a right one otherwise).
    let a = enc.encode("open the drawer").unwrap();
    let b = enc.encode("close the microwave door").unwrap();
    assert!(cosine(&a, &b.iter().map(|x| *x as f64).collect::<Vec<_>>()) < 0.9);
}

#[test]
fn minilm_on_the_gpu_matches_the_cpu() {
    let Some(dir) = minilm_dir() else { return };
    if !gpu_available() {
        return;
    }
    let cpu = TextEncoder::load(&dir).unwrap();
    let gpu = TextEncoder::load_on(&dir, Device::Gpu).unwrap();
    for text in ["open the drawer", "Pick the apple from the counter and place it in the sink."] {
        let (a, b) = (cpu.encode(text).unwrap(), gpu.encode(text).unwrap());
        let c = cosine(&a, &b.iter().map(|x| *x as f64).collect::<Vec<_>>());
        eprintln!("{text:?}: GPU vs CPU cosine 1 - {:.2e}", 1.0 - c);
        assert!(c >= 1.0 - 1e-5, "{text:?}: GPU vs CPU cosine {c}");
    }
}

#[test]
fn cache_serves_repeats_and_persists_on_disk() {
    let Some(dir) = minilm_dir() else { return };
    let tmp = temp_dir("cache");
    let file = tmp.join("embeddings.json");
    let enc = TextEncoder::load(&dir).unwrap().with_disk_cache(&file).unwrap();
    assert_eq!(enc.cache_len(), 0);
    let a = enc.encode("open the drawer").unwrap();
    assert_eq!(enc.encode("open the drawer").unwrap(), a);
    assert_eq!(enc.cache_len(), 1);
    assert_eq!(enc.encode_uncached("open the drawer").unwrap(), a, "the forward pass is deterministic");
    assert!(file.is_file());
    let again = TextEncoder::load(&dir).unwrap().with_disk_cache(&file).unwrap();
    assert_eq!(again.cache_len(), 1, "the disk cache was not read back");
    assert_eq!(again.encode("open the drawer").unwrap(), a);
    let t = again.encode_tensor("open the drawer", Device::Cpu).unwrap();
    assert_eq!(t.shape(), &[384]);
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn missing_files_are_named_with_the_setup_hint() {
    let tmp = temp_dir("missing");
    let e = TextEncoder::load(&tmp).err().expect("an empty directory must not load").to_string();
    assert!(e.contains("config.json") && e.contains("make setup"), "{e}");
    let e = TextEncoder::load(tmp.join("nope")).err().unwrap().to_string();
    assert!(e.contains("nope") && e.contains("make setup"), "{e}");
    std::fs::write(tmp.join("config.json"), "{\"model_type\": \"bert\"}").unwrap();
    let e = TextEncoder::load(&tmp).err().unwrap().to_string();
    assert!(e.contains("model.safetensors"), "{e}");
    std::fs::remove_dir_all(&tmp).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Tiny random checkpoints.

fn write_safetensors(path: &Path, tensors: &[(String, Vec<usize>, Vec<f32>)]) {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| (n.clone(), s.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views: Vec<(String, TensorView)> =
        bytes.iter().map(|(n, s, b)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).unwrap())).collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

/// A word-level tokenizer.json with CLIP's start/end tokens around the words.
fn word_tokenizer(words: &[&str]) -> String {
    let mut vocab = serde_json::Map::new();
    for (i, w) in ["<|startoftext|>", "<|endoftext|>", "[UNK]"].iter().chain(words).enumerate() {
        vocab.insert(w.to_string(), i.into());
    }
    let special = |id: u32, s: &str| {
        serde_json::json!({"id": id, "content": s, "single_word": false, "lstrip": false, "rstrip": false,
                           "normalized": false, "special": true})
    };
    let tok = |s: &str| serde_json::json!({"SpecialToken": {"id": s, "type_id": 0}});
    serde_json::json!({
        "version": "1.0", "truncation": null, "padding": null,
        "added_tokens": [special(0, "<|startoftext|>"), special(1, "<|endoftext|>")],
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Whitespace"},
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [tok("<|startoftext|>"), {"Sequence": {"id": "A", "type_id": 0}}, tok("<|endoftext|>")],
            "pair": [tok("<|startoftext|>"), {"Sequence": {"id": "A", "type_id": 0}}, tok("<|endoftext|>"),
                     {"Sequence": {"id": "B", "type_id": 1}}, tok("<|endoftext|>")],
            "special_tokens": {
                "<|startoftext|>": {"id": "<|startoftext|>", "ids": [0], "tokens": ["<|startoftext|>"]},
                "<|endoftext|>": {"id": "<|endoftext|>", "ids": [1], "tokens": ["<|endoftext|>"]}
            }
        },
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "[UNK]"}
    })
    .to_string()
}

const WORDS: [&str; 9] = ["open", "close", "the", "drawer", "door", "microwave", "turn", "on", "stove"];
const H: usize = 16;
const HEADS: usize = 4;
const INTER: usize = 32;
const LAYERS: usize = 2;
const CTX: usize = 12;
const PROJ: usize = 8;
const VOCAB: usize = 3 + WORDS.len();

fn clip_tensors() -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let mut t = Vec::new();
    let mut seed = 1;
    let mut push = |name: String, shape: Vec<usize>, scale: f32, offset: f32| {
        seed += 1;
        let v = common::rand(shape.iter().product(), seed, scale).into_iter().map(|x| x + offset).collect();
        t.push((name, shape, v));
    };
    push("text_model.embeddings.token_embedding.weight".into(), vec![VOCAB, H], 1.0, 0.0);
    push("text_model.embeddings.position_embedding.weight".into(), vec![CTX, H], 0.5, 0.0);
    for i in 0..LAYERS {
        let p = format!("text_model.encoder.layers.{i}.");
        for ln in ["layer_norm1", "layer_norm2"] {
            push(format!("{p}{ln}.weight"), vec![H], 0.2, 1.0);
            push(format!("{p}{ln}.bias"), vec![H], 0.2, 0.0);
        }
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            push(format!("{p}self_attn.{proj}.weight"), vec![H, H], 0.5, 0.0);
            push(format!("{p}self_attn.{proj}.bias"), vec![H], 0.1, 0.0);
        }
        push(format!("{p}mlp.fc1.weight"), vec![INTER, H], 0.5, 0.0);
        push(format!("{p}mlp.fc1.bias"), vec![INTER], 0.1, 0.0);
        push(format!("{p}mlp.fc2.weight"), vec![H, INTER], 0.3, 0.0);
        push(format!("{p}mlp.fc2.bias"), vec![H], 0.1, 0.0);
    }
    push("text_model.final_layer_norm.weight".into(), vec![H], 0.2, 1.0);
    push("text_model.final_layer_norm.bias".into(), vec![H], 0.2, 0.0);
    push("text_projection.weight".into(), vec![PROJ, H], 0.5, 0.0);
    t
}

fn write_tiny_clip(dir: &Path, tensors: &[(String, Vec<usize>, Vec<f32>)]) {
    write_tiny_clip_eos(dir, tensors, 1)
}

fn write_tiny_clip_eos(dir: &Path, tensors: &[(String, Vec<usize>, Vec<f32>)], eos: u32) {
    let cfg = serde_json::json!({
        "model_type": "clip",
        "projection_dim": PROJ,
        "text_config": {
            "vocab_size": VOCAB, "hidden_size": H, "intermediate_size": INTER, "num_hidden_layers": LAYERS,
            "num_attention_heads": HEADS, "max_position_embeddings": CTX, "hidden_act": "quick_gelu",
            "layer_norm_eps": 1e-5, "eos_token_id": eos
        }
    });
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    std::fs::write(dir.join("tokenizer.json"), word_tokenizer(&WORDS)).unwrap();
    write_safetensors(&dir.join("model.safetensors"), tensors);
}

/// CLIP's text forward written out with plain loops in f64 (pre-LN, causal softmax, quick_gelu,
/// the end-of-text row, projection, L2 normalisation).
fn naive_clip(tensors: &[(String, Vec<usize>, Vec<f32>)], ids: &[u32], eos: usize) -> Vec<f64> {
    let w: HashMap<&str, Vec<f64>> =
        tensors.iter().map(|(n, _, v)| (n.as_str(), v.iter().map(|x| *x as f64).collect())).collect();
    let g = |n: &str| &w[n];
    let l = ids.len();
    let ln = |x: &[f64], name: &str| -> Vec<f64> {
        let (gw, gb) = (g(&format!("{name}.weight")), g(&format!("{name}.bias")));
        x.chunks(H)
            .flat_map(|r| {
                let m = r.iter().sum::<f64>() / H as f64;
                let v = r.iter().map(|a| (a - m).powi(2)).sum::<f64>() / H as f64;
                (0..H).map(move |j| (r[j] - m) / (v + 1e-5).sqrt() * gw[j] + gb[j]).collect::<Vec<_>>()
            })
            .collect()
    };
    let lin = |x: &[f64], name: &str, n_in: usize, n_out: usize, bias: bool| -> Vec<f64> {
        let wt = g(&format!("{name}.weight"));
        let b = if bias { Some(g(&format!("{name}.bias"))) } else { None };
        x.chunks(n_in)
            .flat_map(|r| {
                (0..n_out)
                    .map(|o| (0..n_in).map(|i| r[i] * wt[o * n_in + i]).sum::<f64>() + b.map_or(0.0, |b| b[o]))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let (tok, pos) = (g("text_model.embeddings.token_embedding.weight"), g("text_model.embeddings.position_embedding.weight"));
    let mut x: Vec<f64> =
        (0..l).flat_map(|i| (0..H).map(move |j| tok[ids[i] as usize * H + j] + pos[i * H + j])).collect();
    let d = H / HEADS;
    for li in 0..LAYERS {
        let p = format!("text_model.encoder.layers.{li}.");
        let hn = ln(&x, &format!("{p}layer_norm1"));
        let q = lin(&hn, &format!("{p}self_attn.q_proj"), H, H, true);
        let k = lin(&hn, &format!("{p}self_attn.k_proj"), H, H, true);
        let v = lin(&hn, &format!("{p}self_attn.v_proj"), H, H, true);
        let mut ctx = vec![0.0; l * H];
        for h in 0..HEADS {
            for i in 0..l {
                let s: Vec<f64> = (0..=i)
                    .map(|j| (0..d).map(|e| q[i * H + h * d + e] * k[j * H + h * d + e]).sum::<f64>() / (d as f64).sqrt())
                    .collect();
                let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                let z: f64 = s.iter().map(|a| (a - mx).exp()).sum();
                for (j, sj) in s.iter().enumerate() {
                    for e in 0..d {
                        ctx[i * H + h * d + e] += (sj - mx).exp() / z * v[j * H + h * d + e];
                    }
                }
            }
        }
        let a = lin(&ctx, &format!("{p}self_attn.out_proj"), H, H, true);
        x.iter_mut().zip(&a).for_each(|(x, a)| *x += a);
        let hn = ln(&x, &format!("{p}layer_norm2"));
        let f: Vec<f64> =
            lin(&hn, &format!("{p}mlp.fc1"), H, INTER, true).iter().map(|a| a / (1.0 + (-1.702 * a).exp())).collect();
        let f = lin(&f, &format!("{p}mlp.fc2"), INTER, H, true);
        x.iter_mut().zip(&f).for_each(|(x, a)| *x += a);
    }
    let x = ln(&x, "text_model.final_layer_norm");
    let out = lin(&x[eos * H..(eos + 1) * H], "text_projection", H, PROJ, false);
    let n = out.iter().map(|a| a * a).sum::<f64>().sqrt();
    out.iter().map(|a| a / n).collect()
}

#[test]
fn tiny_clip_text_tower_matches_a_naive_forward() {
    let tmp = temp_dir("clip");
    let tensors = clip_tensors();
    write_tiny_clip(&tmp, &tensors);
    let enc = TextEncoder::load(&tmp).unwrap();
    assert_eq!(enc.dim(), PROJ);
    for text in ["open the drawer", "Turn on the stove", "close the microwave door"] {
        let ids = enc.tokenize(text).unwrap();
        assert_eq!(ids[0], 0);
        assert_eq!(*ids.last().unwrap(), 1);
        let got = enc.encode(text).unwrap();
        let want = naive_clip(&tensors, &ids, ids.len() - 1);
        let max_diff = got.iter().zip(&want).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        assert!(max_diff < 1e-4, "{text:?}: max |diff| {max_diff}\n got {got:?}\nwant {want:?}");
        // Causality: the pooled end-of-text state depends on every token, so another word changes it.
    }
    let a = enc.encode("open the drawer").unwrap();
    let b = enc.encode("open the door").unwrap();
    assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3));
    if gpu_available() {
        let gpu = TextEncoder::load_on(&tmp, Device::Gpu).unwrap();
        let g = gpu.encode("open the drawer").unwrap();
        let max_diff = g.iter().zip(&a).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(max_diff < 1e-4, "tiny CLIP GPU vs CPU: max |diff| {max_diff}");
    }
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn clip_pools_at_the_first_eos_or_at_the_largest_id_for_legacy_configs() {
    let tmp = temp_dir("clip-eos");
    write_tiny_clip_eos(&tmp, &clip_tensors(), 1);
    let enc = TextEncoder::load(&tmp).unwrap();
    let Tower::Clip(c) = enc.tower() else { panic!("expected a CLIP tower") };
    assert_eq!(c.eos_position(&[0, 5, 1, 7, 1]), 2);
    // eos_token_id 2 is what old CLIP configs carry; Hugging Face then pools at argmax(ids)
    // (OpenAI's end-of-text token has the largest id).
    write_tiny_clip_eos(&tmp, &clip_tensors(), 2);
    let enc = TextEncoder::load(&tmp).unwrap();
    let Tower::Clip(c) = enc.tower() else { panic!("expected a CLIP tower") };
    assert_eq!(c.eos_position(&[0, 5, 9, 7, 9]), 2);
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn missing_and_misshapen_tensors_name_the_file_and_tensor() {
    let tmp = temp_dir("badtensor");
    let mut tensors = clip_tensors();
    let gone = tensors.iter().position(|(n, _, _)| n == "text_model.encoder.layers.1.mlp.fc1.bias").unwrap();
    tensors.remove(gone);
    write_tiny_clip(&tmp, &tensors);
    let e = TextEncoder::load(&tmp).err().unwrap();
    assert!(matches!(e, TextError::MissingTensor { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("model.safetensors") && msg.contains("text_model.encoder.layers.1.mlp.fc1.bias"), "{msg}");

    let mut tensors = clip_tensors();
    let i = tensors.iter().position(|(n, _, _)| n == "text_model.final_layer_norm.weight").unwrap();
    tensors[i] = (tensors[i].0.clone(), vec![H + 1], vec![1.0; H + 1]);
    write_tiny_clip(&tmp, &tensors);
    let msg = TextEncoder::load(&tmp).err().unwrap().to_string();
    assert!(msg.contains("final_layer_norm.weight") && msg.contains(&format!("[{}]", H + 1)), "{msg}");
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn encoder_is_shareable_across_rollout_threads() {
    // Compile-time: eval runs rollouts in parallel against one encoder and its cache.
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<TextEncoder>();
}

/// Runs `fpv embed ARGS...` and parses one JSON array per output line.
fn fpv_embed(args: &[&str]) -> Result<Vec<Vec<f32>>, String> {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fpv")).arg("embed").args(args).output().expect("running fpv");
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    let text = String::from_utf8(out.stdout).unwrap();
    Ok(text.lines().map(|l| serde_json::from_str::<Vec<f32>>(l).unwrap_or_else(|e| panic!("not a JSON array: {l:?}: {e}"))).collect())
}

#[test]
fn fpv_embed_prints_one_exact_json_array_per_text() {
    let Some(dir) = minilm_dir() else { return };
    let enc = TextEncoder::load(&dir).unwrap();
    let texts = ["open the drawer", "close the microwave door"];
    let d = dir.to_string_lossy().into_owned();
    let got = fpv_embed(&[texts[0], texts[1], "--model", &d]).unwrap();
    assert_eq!(got.len(), 2);
    for (t, g) in texts.iter().zip(&got) {
        assert_eq!(g, &enc.encode(t).unwrap(), "{t:?}: the printed values must round-trip exactly");
    }
    // The default model folder is the same MiniLM.
    assert_eq!(fpv_embed(&[texts[0]]).unwrap()[0], got[0]);
}

#[test]
fn fpv_embed_loads_a_clip_tower_and_names_a_missing_model() {
    let tmp = temp_dir("clip-cli");
    write_tiny_clip(&tmp, &clip_tensors());
    let d = tmp.to_string_lossy().into_owned();
    let got = fpv_embed(&["open the drawer", "--model", &d]).unwrap();
    assert_eq!(got, vec![TextEncoder::load(&tmp).unwrap().encode("open the drawer").unwrap()]);
    let missing = tmp.join("nowhere").to_string_lossy().into_owned();
    let err = fpv_embed(&["x", "--model", &missing]).unwrap_err();
    assert!(err.contains("nowhere"), "the error must name the folder: {err}");
    std::fs::remove_dir_all(&tmp).unwrap();
}
