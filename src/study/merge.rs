//! Shard files and `--merge`: each shard writes what it ran with the fingerprint of the plan (study)
//! or of the run and its evaluation settings (eval); merging refuses shards of different plans or
//! runs, a missing or repeated shard, and an item run twice or never.

use super::plan::ResolvedPlan;
use super::report::CellResult;
use super::shard::Shard;
use crate::eval::EpisodeResult;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What one `fpv study --shard I/N` ran.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyShardFile {
    /// The plan's fingerprint.
    pub fingerprint: String,
    /// The plan itself (to name the fields that differ).
    pub plan: ResolvedPlan,
    /// Which shard.
    pub shard: Shard,
    /// Its finished cells.
    pub cells: Vec<CellResult>,
}

/// What one `fpv eval --shard I/N` ran (and, with `Shard::ALL`, an unsharded eval).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalShardFile {
    /// Fingerprint of the evaluated run (its config and EMA weights).
    pub run: String,
    /// Model name.
    pub model: String,
    /// (task, group) in order.
    pub tasks: Vec<(String, String)>,
    /// Episodes per task.
    pub episodes_per_task: usize,
    /// Split.
    pub split: String,
    /// Seed of episode 0.
    pub seed: u64,
    /// Render size.
    pub render_size: usize,
    /// Points per cloud.
    pub points: usize,
    /// `--execute` (None: the whole chunk); absent in files written before 2026-12-18.
    #[serde(default)]
    pub execute: Option<usize>,
    /// `--fixed-noise`; absent in files written before 2026-12-18.
    #[serde(default)]
    pub fixed_noise: bool,
    /// Which shard.
    pub shard: Shard,
    /// Its episodes.
    pub episodes: Vec<EpisodeResult>,
}

/// One setting of an evaluation that every shard of it must share: what it is, the `fpv eval`
/// flag that sets it, and its value as text.
pub struct EvalSetting {
    /// What it is, in words ("episodes per task").
    pub what: &'static str,
    /// The `fpv eval` flag that sets it ("--episodes").
    pub flag: &'static str,
    /// Its value.
    pub value: String,
}

impl EvalShardFile {
    /// The settings that make two shard files parts of the same evaluation (everything but the
    /// shard and its episodes), in a fixed order.
    pub fn settings(&self) -> Vec<EvalSetting> {
        let s = |what, flag, value: String| EvalSetting { what, flag, value };
        vec![
            s("run fingerprint (config + EMA weights)", "--run", self.run.clone()),
            s("tasks", "--tasks", format!("{:?}", self.tasks)),
            s("episodes per task", "--episodes", self.episodes_per_task.to_string()),
            s("split", "--split", self.split.clone()),
            s("seed", "--seed", self.seed.to_string()),
            s("render size", "--render-size", self.render_size.to_string()),
            s("points", "--points", self.points.to_string()),
            s("actions executed per chunk", "--execute", format!("{:?}", self.execute)),
            s("fixed noise", "--fixed-noise", self.fixed_noise.to_string()),
        ]
    }

    /// The first setting in which `other` differs from `self`: (self's, other's).
    pub fn first_difference(&self, other: &EvalShardFile) -> Option<(EvalSetting, EvalSetting)> {
        self.settings().into_iter().zip(other.settings()).find(|(a, b)| a.value != b.value)
    }
}

/// `DIR/shard-*-of-*.json`, sorted.
pub fn shard_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {} for shard files", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().and_then(|s| s.to_str()).unwrap_or("");
            n.starts_with("shard-") && n.ends_with(".json")
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{} holds no shard-I-of-N.json files; run the shards (--shard I/N) first", dir.display());
    }
    Ok(v)
}

fn read<T: for<'de> Deserialize<'de>>(p: &Path) -> Result<T> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow!("{}: not a shard file of this kind: {e}", p.display()))
}

/// `allow_missing`: a `--partial` merge of the shards finished so far (a repeated shard or a mix
/// of splits is still refused).
fn check_shards(shards: &[(PathBuf, Shard)], allow_missing: bool) -> Result<()> {
    if shards.is_empty() {
        bail!("no shard files to merge");
    }
    let n = shards[0].1.count;
    for (p, s) in shards {
        if s.count != n {
            bail!("{} is shard {s} but {} is shard {}: the shards come from splits into different counts", p.display(), shards[0].0.display(), shards[0].1);
        }
    }
    for i in 0..n {
        let have: Vec<&PathBuf> = shards.iter().filter(|(_, s)| s.index == i).map(|(p, _)| p).collect();
        match have.len() {
            0 if allow_missing => {}
            0 => bail!("shard {i}/{n} is missing (found {} of {n} shard files); run it, then merge again", shards.len()),
            1 => {}
            _ => bail!("shard {i}/{n} appears {} times: {:?}", have.len(), have),
        }
    }
    Ok(())
}

/// Reads and checks the study shard files; returns their cells. `plan` is the plan given to
/// `--merge`, which every shard must have run; `partial` accepts missing shards (their cells are
/// then simply absent: see [`ResolvedPlan::covering`]).
pub fn merge_study(files: &[PathBuf], plan: &ResolvedPlan, partial: bool) -> Result<Vec<CellResult>> {
    let shards: Vec<(PathBuf, StudyShardFile)> = files.iter().map(|p| read(p).map(|s| (p.clone(), s))).collect::<Result<_>>()?;
    for (p, s) in &shards {
        if s.fingerprint != plan.fingerprint() || &s.plan != plan {
            let diff = plan_diff(&s.plan, plan);
            bail!("{} was run with another plan (fingerprint {} vs {} now); differing fields: {diff}", p.display(), s.fingerprint, plan.fingerprint());
        }
    }
    check_shards(&shards.iter().map(|(p, s)| (p.clone(), s.shard)).collect::<Vec<_>>(), partial)?;
    let mut cells: Vec<CellResult> = Vec::new();
    for (p, s) in shards {
        for c in s.cells {
            if cells.iter().any(|x| x.variant == c.variant && x.seed == c.seed && x.unit == c.unit) {
                bail!("{}: cell {} seed {} {} is in two shards", p.display(), c.variant, c.seed, c.unit);
            }
            cells.push(c);
        }
    }
    Ok(cells)
}

/// The fields in which two plans differ, `key: a -> b`, comma-separated.
pub fn plan_diff(a: &ResolvedPlan, b: &ResolvedPlan) -> String {
    let (x, y) = (a.fields(), b.fields());
    let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
    let v: Vec<String> = keys
        .into_iter()
        .filter(|k| x.get(*k).map(|v| &v.0) != y.get(*k).map(|v| &v.0))
        .map(|k| {
            let s = |m: &std::collections::BTreeMap<String, (String, super::plan::Scope)>| m.get(k).map(|v| v.0.clone()).unwrap_or_else(|| "(absent)".into());
            format!("{k}: {} -> {}", s(&x), s(&y))
        })
        .collect();
    if v.is_empty() {
        "none (the fingerprints differ in an unnamed way)".into()
    } else {
        v.join(", ")
    }
}

/// Reads and checks eval shard files; returns the merged file (shard `0/1`, episodes in
/// (task, episode) order).
pub fn merge_eval(files: &[PathBuf]) -> Result<EvalShardFile> {
    let shards: Vec<(PathBuf, EvalShardFile)> = files.iter().map(|p| read(p).map(|s| (p.clone(), s))).collect::<Result<_>>()?;
    if shards.is_empty() {
        bail!("no shard files to merge");
    }
    let (p0, first) = &shards[0];
    for (p, s) in &shards[1..] {
        if let Some((a, b)) = first.first_difference(s) {
            bail!("{} and {} are shards of different evaluations: {} {} vs {}", p0.display(), p.display(), a.what, a.value, b.value);
        }
    }
    check_shards(&shards.iter().map(|(p, s)| (p.clone(), s.shard)).collect::<Vec<_>>(), false)?;
    let mut out = first.clone();
    out.shard = Shard::ALL;
    out.episodes = shards.iter().flat_map(|(_, s)| s.episodes.iter().cloned()).collect();
    let pos = |t: &str| out.tasks.iter().position(|x| x.0 == t).unwrap_or(usize::MAX);
    out.episodes.sort_by_key(|e| (pos(&e.task), e.episode));
    for (ti, (t, _)) in out.tasks.iter().enumerate() {
        for e in 0..out.episodes_per_task {
            let n = out.episodes.iter().filter(|x| pos(&x.task) == ti && x.episode == e).count();
            if n != 1 {
                bail!("{t} episode {e} was run {n} times across the shards (expected once)");
            }
        }
    }
    if out.episodes.len() != out.tasks.len() * out.episodes_per_task {
        bail!("the shards hold {} episodes, expected {} tasks x {}", out.episodes.len(), out.tasks.len(), out.episodes_per_task);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(i: usize, n: usize, run: &str) -> EvalShardFile {
        let tasks = vec![("A".to_string(), "G".to_string()), ("B".to_string(), "G".to_string())];
        let shard = Shard::new(i, n).unwrap();
        let episodes = (0..2 * 3)
            .filter(|&j| shard.owns(j))
            .map(|j| EpisodeResult { task: tasks[j / 3].0.clone(), group: "G".into(), episode: j % 3, seed: 10 + (j % 3) as u64, success: j % 2 == 0, steps: j, ..Default::default() })
            .collect();
        EvalShardFile { run: run.into(), model: "m".into(), tasks, episodes_per_task: 3, split: "eval".into(), seed: 10, render_size: 64, points: 256, execute: None, fixed_noise: false, shard, episodes }
    }

    #[test]
    fn merges_eval_shards_and_refuses_mismatches() {
        let dir = std::env::temp_dir().join(format!("fpvnet-merge-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let put = |f: &EvalShardFile, name: &str| {
            let p = dir.join(name);
            std::fs::write(&p, serde_json::to_string(f).unwrap()).unwrap();
            p
        };
        let a = put(&file(0, 2, "r"), "shard-0-of-2.json");
        let b = put(&file(1, 2, "r"), "shard-1-of-2.json");
        let m = merge_eval(&[b.clone(), a.clone()]).unwrap();
        let whole = file(0, 1, "r");
        assert_eq!(m.episodes, whole.episodes);
        assert_eq!(m.shard, Shard::ALL);
        let e = merge_eval(&[a.clone()]).unwrap_err().to_string();
        assert!(e.contains("shard 1/2 is missing"), "{e}");
        let c = put(&file(1, 2, "other"), "shard-x.json");
        let e = merge_eval(&[a.clone(), c]).unwrap_err().to_string();
        assert!(e.contains("run fingerprint"), "{e}");
        // Shards rolled out differently (chunk execution, sampler noise) never mix.
        let d = put(&EvalShardFile { execute: Some(5), ..file(1, 2, "r") }, "shard-y.json");
        let e = merge_eval(&[a.clone(), d]).unwrap_err().to_string();
        assert!(e.contains("actions executed per chunk None vs Some(5)"), "{e}");
        let f = put(&EvalShardFile { fixed_noise: true, ..file(1, 2, "r") }, "shard-z.json");
        let e = merge_eval(&[a.clone(), f]).unwrap_err().to_string();
        assert!(e.contains("fixed noise false vs true"), "{e}");
        // A file from before these fields existed reads as the defaults.
        let mut old = serde_json::to_value(file(1, 2, "r")).unwrap();
        old.as_object_mut().unwrap().retain(|k, _| k != "execute" && k != "fixed_noise");
        let g = dir.join("shard-old.json");
        std::fs::write(&g, old.to_string()).unwrap();
        assert_eq!(merge_eval(&[a.clone(), g]).unwrap().episodes, whole.episodes);
        assert_eq!(shard_files(&dir).unwrap().len(), 6);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
