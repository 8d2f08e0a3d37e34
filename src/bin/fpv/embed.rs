//! `fpv embed`: the frozen text encoder's embedding of each text, one JSON array per line.

use anyhow::{Context, Result};
use clap::Args;
use fpvnet::text::{default_model_dir, TextEncoder};
use fpvnet::Device;
use std::io::Write;
use std::path::PathBuf;

/// `fpv embed`.
#[derive(Args, Debug)]
pub struct EmbedCmd {
    /// The texts to embed (each one line of output, in order).
    #[arg(required = true, num_args = 1..)]
    pub texts: Vec<String>,
    /// Model folder with config.json, model.safetensors and tokenizer.json (MiniLM or a CLIP text
    /// tower); default: $FPV_TEXT_MODEL, else third_party/minilm.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// cpu, gpu or auto (a hardware GPU if there is one).
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// Prints `[x0,x1,...]` per text, with f32 values printed exactly (shortest round-trip form).
pub fn run(a: &EmbedCmd) -> Result<()> {
    let device = Device::from_name(&a.device)?;
    let dir = a.model.clone().unwrap_or_else(default_model_dir);
    let enc = TextEncoder::load_on(&dir, device).with_context(|| format!("loading the text encoder from {}", dir.display()))?;
    let mut out = std::io::stdout().lock();
    for t in &a.texts {
        let v = enc.encode(t).with_context(|| format!("embedding {t:?}"))?;
        let items: Vec<String> = v.iter().map(|x| format!("{x:?}")).collect();
        writeln!(out, "[{}]", items.join(","))?;
    }
    Ok(())
}
