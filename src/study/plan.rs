//! Study plans (`studies/*.toml`): what to collect, train and evaluate, resolved into a
//! [`ResolvedPlan`] whose every field is compared with the one stored in the output folder, so a
//! changed plan that would invalidate finished work is refused with the field's name.
//!
//! A plan file's top level is its CPU-sized default; a `[paper_scale]` table overrides any of the
//! top-level fields for `--paper-scale`, where each variant's `paper_config` (and `paper_set`)
//! replace its `config` (and `set`). Paths are relative to the plan file.

use crate::model::config::upgrade_legacy_layout;
use crate::model::Config;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One model of the study, as written in the plan.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantSpec {
    /// Name (a folder name: letters, digits, `_`, `-`); the model's config name becomes this.
    pub name: String,
    /// Config file (configs/*.toml), relative to the plan file.
    pub config: String,
    /// Fields overriding the config file's, as a TOML table (e.g. `{ fpvnet = { variant = "concat" } }`).
    #[serde(default)]
    pub set: Option<toml::Table>,
    /// Key of the paper's numbers for this model in the paper-numbers file (e.g. `fpv_mlp`).
    #[serde(default)]
    pub paper: Option<String>,
    /// Config file used by `--paper-scale` (the paper's sizes).
    #[serde(default)]
    pub paper_config: Option<String>,
    /// Overrides used with `paper_config`.
    #[serde(default)]
    pub paper_set: Option<toml::Table>,
}

/// How many policies a cell trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainPer {
    /// One policy per task group, trained on that group's demos (the paper's protocol).
    Group,
    /// One policy for all the plan's tasks.
    All,
}

/// A plan file as written (after `[paper_scale]` was applied).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Study name.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: Option<String>,
    /// File of the paper's numbers (studies/paper.toml), relative to the plan file.
    #[serde(default)]
    pub paper_numbers: Option<String>,
    /// Task groups (`all` for every task).
    #[serde(default)]
    pub groups: Vec<String>,
    /// Single tasks, besides the groups.
    #[serde(default)]
    pub tasks: Vec<String>,
    /// One policy per group (the paper) or one for all tasks.
    #[serde(default = "default_train_per")]
    pub train_per: TrainPer,
    /// Expert demos per task (collected once, shared by every cell).
    pub demos: usize,
    /// Scene seed of the first collection attempt (train split).
    #[serde(default)]
    pub collect_seed: u64,
    /// Rendered image size of the demos.
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    /// Points per stored cloud.
    #[serde(default = "default_points")]
    pub points: usize,
    /// The expert's tracking gain (`fpv collect --expert-gain`).
    #[serde(default = "default_expert_gain")]
    pub expert_gain: f64,
    /// Cap on each motion component of the expert's command (`--expert-max-action`).
    #[serde(default = "default_expert_max_action")]
    pub expert_max_action: f64,
    /// How the expert approaches a handle: `waypoints`, `funnel` or `push` (`--expert-approach`).
    #[serde(default = "default_expert_approach")]
    pub expert_approach: String,
    /// Differently perturbed demos of each kitchen: one file per noise seed 0..N
    /// (`--noise-seed`), all of them trained on (DART coverage; 1: one file per task).
    #[serde(default = "default_noise_seeds")]
    pub noise_seeds: u64,
    /// Fraction of each file's demos held out in `mask/valid` (`--valid-fraction`); a study
    /// trains on `mask/train` only, so 0 trains on every demo.
    #[serde(default = "default_valid_fraction")]
    pub valid_fraction: f64,
    /// Actions executed per sampled chunk in the evaluations (default: all of them).
    #[serde(default)]
    pub execute: Option<usize>,
    /// Training seeds (each is a cell per variant and unit).
    pub seeds: Vec<u64>,
    /// Optimiser steps per training (exactly one of `steps` and `epochs`).
    #[serde(default)]
    pub steps: Option<u64>,
    /// Epochs per training.
    #[serde(default)]
    pub epochs: Option<usize>,
    /// Evaluation episodes per task.
    pub episodes: usize,
    /// Scene seed of episode 0 of every task (episode i uses eval_seed + i).
    #[serde(default = "default_eval_seed")]
    pub eval_seed: u64,
    /// Evaluation split.
    #[serde(default = "default_split")]
    pub split: String,
    /// Write a GIF of each task's first episode per cell.
    #[serde(default)]
    pub gifs: bool,
    /// The models.
    pub variants: Vec<VariantSpec>,
}

fn default_train_per() -> TrainPer {
    TrainPer::Group
}
fn default_image_size() -> usize {
    128
}
fn default_points() -> usize {
    4096
}
/// `fpv collect`'s default gain (`sim::expert::DEFAULT_GAIN`, which needs the `sim` feature).
fn default_expert_gain() -> f64 {
    0.8
}
fn default_expert_max_action() -> f64 {
    1.0
}
fn default_expert_approach() -> String {
    "waypoints".into()
}
fn default_noise_seeds() -> u64 {
    1
}
/// `fpv collect`'s default (`data::hdf5::DEFAULT_VALID_FRACTION`, which needs the `sim` feature).
fn default_valid_fraction() -> f64 {
    0.1
}
fn default_eval_seed() -> u64 {
    1_000_000
}
fn default_split() -> String {
    "eval".into()
}

/// A training unit: the tasks one policy is trained on and evaluated on.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Unit {
    /// Group name, or `all`.
    pub name: String,
    /// Its task names.
    pub tasks: Vec<String>,
}

/// How a study's demos are collected (beyond their count, seeds and sizes). Plans stored before
/// these fields existed read as the defaults they were collected with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollectStyle {
    /// The expert's tracking gain.
    pub expert_gain: f64,
    /// Cap on each motion component of its command.
    pub expert_max_action: f64,
    /// `waypoints`, `funnel` or `push`.
    pub expert_approach: String,
    /// Noise seeds 0..N, one demo file per task each.
    pub noise_seeds: u64,
    /// Fraction of demos held out of training (`mask/valid`).
    #[serde(default = "default_valid_fraction")]
    pub valid_fraction: f64,
}

impl Default for CollectStyle {
    fn default() -> Self {
        CollectStyle {
            expert_gain: default_expert_gain(),
            expert_max_action: default_expert_max_action(),
            expert_approach: default_expert_approach(),
            noise_seeds: default_noise_seeds(),
            valid_fraction: default_valid_fraction(),
        }
    }
}

/// A variant with its config resolved (file + overrides, validated, in canonical TOML).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResolvedVariant {
    /// Name.
    pub name: String,
    /// Key into the paper's numbers.
    pub paper: Option<String>,
    /// The full config (canonical TOML; `train.seed` is replaced per cell).
    pub config: String,
}

/// Everything a study's results depend on; stored as `plan.lock.json` in the output folder and in
/// every shard file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResolvedPlan {
    /// Study name.
    pub name: String,
    /// `cpu` or `paper`.
    pub scale: String,
    /// (task, group) in evaluation order.
    pub tasks: Vec<(String, String)>,
    /// Training units.
    pub train_per: TrainPer,
    /// The units.
    pub units: Vec<Unit>,
    /// Demos per task.
    pub demos: usize,
    /// First collection seed.
    pub collect_seed: u64,
    /// Demo image size.
    pub image_size: usize,
    /// Demo points.
    pub points: usize,
    /// The expert and its noise seeds.
    #[serde(default)]
    pub collect: CollectStyle,
    /// Actions executed per chunk in the evaluations (`None`: all).
    #[serde(default)]
    pub execute: Option<usize>,
    /// Training seeds.
    pub seeds: Vec<u64>,
    /// Steps per training.
    pub steps: Option<u64>,
    /// Epochs per training.
    pub epochs: Option<usize>,
    /// Episodes per task.
    pub episodes: usize,
    /// First evaluation seed.
    pub eval_seed: u64,
    /// Evaluation split.
    pub split: String,
    /// The variants.
    pub variants: Vec<ResolvedVariant>,
}

/// One cell of the grid.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Cell {
    /// Position in the plan's canonical order (what shards split).
    pub index: usize,
    /// Variant name.
    pub variant: String,
    /// Training seed.
    pub seed: u64,
    /// Unit name.
    pub unit: String,
}

impl Cell {
    /// Folder of the cell under the study's output folder.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join("cells").join(&self.variant).join(format!("seed{}", self.seed)).join(&self.unit)
    }

    /// `variant seed N unit` for messages.
    pub fn label(&self) -> String {
        format!("{} seed {} {}", self.variant, self.seed, self.unit)
    }
}

/// What a changed field would invalidate.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Scope {
    /// The collected demos (and so every cell).
    Data,
    /// Every trained cell.
    Train,
    /// The cells of one variant.
    Variant(String),
    /// Every evaluated (finished) cell.
    Eval,
    /// Nothing (labels, added or removed seeds and variants).
    Nothing,
}

fn merge_tables(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// `over` (a variant's `set`) merged into `base` (its config file's table), both first brought
/// to the current config layout: plans and configs written before `[fpvnet]` existed set FPV-Net's
/// sizes under `model`, and a key must not then arrive in both places. Both move by the
/// architecture the merged config will have (the override's, else the file's).
fn merge_config_tables(base: &mut toml::Table, over: &toml::Table, label: &str) -> Result<()> {
    let model_arch = |t: &toml::Table| t.get("model").and_then(|m| m.as_table()).and_then(|m| m.get("architecture")).cloned();
    let arch = model_arch(over).or_else(|| model_arch(base));
    let mut over = over.clone();
    for t in [&mut *base, &mut over] {
        upgrade_as(t, arch.as_ref(), label)?;
    }
    merge_tables(base, &over);
    Ok(())
}

/// [`upgrade_legacy_layout`] of `t` as if its `model.architecture` were `arch` (when `t` has a
/// `[model]` table and `arch` is given); `t`'s own `model.architecture` is left as it was.
fn upgrade_as(t: &mut toml::Table, arch: Option<&toml::Value>, label: &str) -> Result<()> {
    let has_model = matches!(t.get("model"), Some(toml::Value::Table(_)));
    let Some(arch) = arch.filter(|_| has_model) else {
        upgrade_legacy_layout(t, label)?;
        return Ok(());
    };
    let own = match t.get_mut("model") {
        Some(toml::Value::Table(m)) => m.insert("architecture".into(), arch.clone()),
        _ => None,
    };
    let done = upgrade_legacy_layout(t, label);
    if let Some(toml::Value::Table(m)) = t.get_mut("model") {
        match own {
            Some(a) => m.insert("architecture".into(), a),
            None => m.remove("architecture"),
        };
    }
    done?;
    Ok(())
}

fn valid_name(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

impl Plan {
    /// Reads a plan file; `paper_scale` applies its `[paper_scale]` table.
    pub fn load(path: &Path, paper_scale: bool) -> Result<Plan> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the plan {}", path.display()))?;
        Plan::from_toml(&text, paper_scale).with_context(|| format!("plan {}", path.display()))
    }

    /// Parses plan text (see [`Plan::load`]).
    pub fn from_toml(text: &str, paper_scale: bool) -> Result<Plan> {
        let mut table: toml::Table = text.parse().map_err(|e| anyhow!("not valid TOML: {e}"))?;
        let over = table.remove("paper_scale");
        if paper_scale {
            match over {
                Some(toml::Value::Table(o)) => {
                    // `steps` and `epochs` exclude each other: giving one here replaces the other.
                    for (a, b) in [("epochs", "steps"), ("steps", "epochs")] {
                        if o.contains_key(a) {
                            table.remove(b);
                        }
                    }
                    merge_tables(&mut table, &o)
                }
                Some(_) => bail!("`paper_scale` must be a table"),
                None => bail!("--paper-scale: the plan has no [paper_scale] table"),
            }
        }
        let plan: Plan = toml::Value::Table(table).try_into().map_err(|e| anyhow!("{e}"))?;
        Ok(plan)
    }

    /// Checks the plan and resolves groups, units and configs. `resolve_group` maps a group name
    /// (or `all`) to its (task, group) pairs and `task_group` a task to its group, both with errors
    /// that list the valid names; `base` is the plan file's folder.
    pub fn resolve(
        &self,
        base: &Path,
        paper_scale: bool,
        resolve_group: &dyn Fn(&str) -> Result<Vec<(String, String)>>,
        task_group: &dyn Fn(&str) -> Result<String>,
    ) -> Result<ResolvedPlan> {
        if !valid_name(&self.name) {
            bail!("name: {:?} is not a folder name (letters, digits, _ and - only)", self.name);
        }
        if self.groups.is_empty() && self.tasks.is_empty() {
            bail!("groups / tasks: the plan names no task; give `groups = [\"Drawer\", ...]` or `tasks = [...]`");
        }
        if self.demos == 0 {
            bail!("demos: expected at least 1, found 0");
        }
        if self.episodes == 0 {
            bail!("episodes: expected at least 1, found 0");
        }
        if self.seeds.is_empty() {
            bail!("seeds: expected at least one training seed, found an empty list");
        }
        let mut seen = self.seeds.clone();
        seen.sort();
        seen.dedup();
        if seen.len() != self.seeds.len() {
            bail!("seeds: {:?} repeats a seed", self.seeds);
        }
        match (self.steps, self.epochs) {
            (Some(0), _) | (_, Some(0)) => bail!("steps / epochs: expected at least 1, found 0"),
            (Some(_), Some(_)) => bail!("steps / epochs: give one of them, found both"),
            (None, None) => bail!("steps / epochs: give one of them (steps per training, or epochs), found neither"),
            _ => {}
        }
        if self.split != "eval" && self.split != "train" {
            bail!("split: expected \"eval\" or \"train\", found {:?}", self.split);
        }
        if self.image_size == 0 || self.points == 0 {
            bail!("image_size / points: expected at least 1, found {} / {}", self.image_size, self.points);
        }
        if !(self.expert_gain > 0.0 && self.expert_gain <= 1.0) {
            bail!("expert_gain: expected a fraction in (0, 1], found {}", self.expert_gain);
        }
        if !(self.expert_max_action > 0.0 && self.expert_max_action <= 1.0) {
            bail!("expert_max_action: expected a cap in (0, 1], found {}", self.expert_max_action);
        }
        if !crate::sim::spec::Approach::NAMES.contains(&self.expert_approach.as_str()) {
            bail!("expert_approach: expected one of {:?}, found {:?}", crate::sim::spec::Approach::NAMES, self.expert_approach);
        }
        if !(0.0..1.0).contains(&self.valid_fraction) {
            bail!("valid_fraction: expected a fraction in [0, 1), found {}", self.valid_fraction);
        }
        if self.noise_seeds == 0 {
            bail!("noise_seeds: expected at least 1, found 0");
        }
        if self.execute == Some(0) {
            bail!("execute: expected at least 1 action per chunk (leave it out to execute all), found 0");
        }
        let mut tasks: Vec<(String, String)> = Vec::new();
        let mut units: Vec<Unit> = Vec::new();
        for g in &self.groups {
            let ts = resolve_group(g).with_context(|| format!("groups: {g:?}"))?;
            for t in &ts {
                if !tasks.iter().any(|x| x.0 == t.0) {
                    tasks.push(t.clone());
                }
            }
        }
        for t in &self.tasks {
            let g = task_group(t).with_context(|| format!("tasks: {t:?}"))?;
            if !tasks.iter().any(|x| &x.0 == t) {
                tasks.push((t.clone(), g));
            }
        }
        match self.train_per {
            TrainPer::All => units.push(Unit { name: "all".into(), tasks: tasks.iter().map(|t| t.0.clone()).collect() }),
            TrainPer::Group => {
                for (t, g) in &tasks {
                    match units.iter_mut().find(|u| &u.name == g) {
                        Some(u) => u.tasks.push(t.clone()),
                        None => units.push(Unit { name: g.clone(), tasks: vec![t.clone()] }),
                    }
                }
            }
        }
        if self.variants.is_empty() {
            bail!("variants: the plan names no variant; add [[variants]] tables with name and config");
        }
        let mut variants = Vec::new();
        for v in &self.variants {
            if !valid_name(&v.name) {
                bail!("variants: name {:?} is not a folder name (letters, digits, _ and - only)", v.name);
            }
            if variants.iter().any(|r: &ResolvedVariant| r.name == v.name) {
                bail!("variants: the name {:?} appears twice", v.name);
            }
            let (file, set) = if paper_scale {
                let f = v.paper_config.as_ref().ok_or_else(|| anyhow!("variants.{}: --paper-scale needs `paper_config`, which is missing", v.name))?;
                (f, v.paper_set.as_ref())
            } else {
                (&v.config, v.set.as_ref())
            };
            let path = base.join(file);
            let text = std::fs::read_to_string(&path).with_context(|| format!("variants.{}: reading config {}", v.name, path.display()))?;
            let mut table: toml::Table = text.parse().map_err(|e| anyhow!("variants.{}: {} is not valid TOML: {e}", v.name, path.display()))?;
            let label = format!("variants.{} ({} with the plan's overrides)", v.name, path.display());
            if let Some(s) = set {
                merge_config_tables(&mut table, s, &label)?;
            }
            table.insert("name".into(), toml::Value::String(v.name.clone()));
            let mut cfg = Config::from_toml(&toml::to_string(&table)?, &label)?;
            if let Some(e) = self.epochs {
                cfg.train.epochs = e;
            }
            cfg.train.seed = 0;
            variants.push(ResolvedVariant { name: v.name.clone(), paper: v.paper.clone(), config: cfg.to_toml() });
        }
        Ok(ResolvedPlan {
            name: self.name.clone(),
            scale: if paper_scale { "paper".into() } else { "cpu".into() },
            tasks,
            train_per: self.train_per,
            units,
            demos: self.demos,
            collect_seed: self.collect_seed,
            image_size: self.image_size,
            points: self.points,
            collect: CollectStyle {
                expert_gain: self.expert_gain,
                expert_max_action: self.expert_max_action,
                expert_approach: self.expert_approach.clone(),
                noise_seeds: self.noise_seeds,
                valid_fraction: self.valid_fraction,
            },
            execute: self.execute,
            seeds: self.seeds.clone(),
            steps: self.steps,
            epochs: self.epochs,
            episodes: self.episodes,
            eval_seed: self.eval_seed,
            split: self.split.clone(),
            variants,
        })
    }
}

fn flatten(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                flatten(&format!("{prefix}.{k}"), x, out);
            }
        }
        _ => {
            out.insert(prefix.to_string(), v.to_string());
        }
    }
}

impl ResolvedPlan {
    /// The cells in canonical order: variants, then seeds, then units.
    pub fn cells(&self) -> Vec<Cell> {
        let mut out = Vec::new();
        for v in &self.variants {
            for &s in &self.seeds {
                for u in &self.units {
                    out.push(Cell { index: out.len(), variant: v.name.clone(), seed: s, unit: u.name.clone() });
                }
            }
        }
        out
    }

    /// The plan cut down to the training seeds and units that the finished cells `done` (seed,
    /// unit) cover, for a report over the shards finished so far (`fpv study --merge --partial`);
    /// its name says which seeds each unit has (they may differ). Every variant still needs a
    /// result for each (seed, unit) pair that has any: `StudyReport::build_partial` names a
    /// missing one.
    pub fn covering(&self, done: &[(u64, String)]) -> ResolvedPlan {
        let has = |s: u64, u: &Unit| done.iter().any(|d| d.0 == s && d.1 == u.name);
        let seeds: Vec<u64> = self.seeds.iter().copied().filter(|&s| self.units.iter().any(|u| has(s, u))).collect();
        let units: Vec<Unit> = self.units.iter().filter(|u| self.seeds.iter().any(|&s| has(s, u))).cloned().collect();
        if self.seeds.iter().all(|&s| self.units.iter().all(|u| has(s, u))) {
            return self.clone(); // every seed of every unit: the plan itself
        }
        let tasks = self.tasks.iter().filter(|(t, _)| units.iter().any(|u| u.tasks.contains(t))).cloned().collect();
        // Which seeds each unit has (they may differ: Drawer with both seeds, Doors with one).
        let per_unit: Vec<String> = units
            .iter()
            .map(|u| {
                let s: Vec<u64> = seeds.iter().copied().filter(|&s| has(s, u)).collect();
                format!("{} seeds {s:?}", u.name)
            })
            .collect();
        let name = format!("{} (partial: {} of {} units; {}; plan seeds {:?})", self.name, units.len(), self.units.len(), per_unit.join(", "), self.seeds);
        ResolvedPlan { name, tasks, units, seeds, ..self.clone() }
    }

    /// The config a cell trains with.
    pub fn cell_config(&self, cell: &Cell) -> Result<Config> {
        let v = self.variants.iter().find(|v| v.name == cell.variant).ok_or_else(|| anyhow!("no variant {:?} in the plan", cell.variant))?;
        let mut cfg = Config::from_toml(&v.config, &format!("variants.{}", v.name))?;
        cfg.train.seed = cell.seed;
        Ok(cfg)
    }

    /// A unit by name.
    pub fn unit(&self, name: &str) -> Result<&Unit> {
        self.units.iter().find(|u| u.name == name).ok_or_else(|| anyhow!("no unit {name:?} in the plan"))
    }

    /// Hex FNV-1a of the canonical JSON: shards of one plan carry the same fingerprint.
    pub fn fingerprint(&self) -> String {
        let json = serde_json::to_string(self).unwrap_or_default();
        format!("{:016x}", super::fnv1a(json.as_bytes()))
    }

    /// Every field as `path -> value` (configs flattened to their own keys), with what changing it
    /// would invalidate.
    pub fn fields(&self) -> BTreeMap<String, (String, Scope)> {
        let mut out = BTreeMap::new();
        let tasks: Vec<&str> = self.tasks.iter().map(|t| t.0.as_str()).collect();
        let mut put = |k: &str, v: String, s: Scope| {
            out.insert(k.to_string(), (v, s));
        };
        put("tasks", format!("{tasks:?}"), Scope::Data);
        put("demos", self.demos.to_string(), Scope::Data);
        put("collect_seed", self.collect_seed.to_string(), Scope::Data);
        put("image_size", self.image_size.to_string(), Scope::Data);
        put("points", self.points.to_string(), Scope::Data);
        let c = &self.collect;
        put("expert_gain", c.expert_gain.to_string(), Scope::Data);
        put("expert_max_action", c.expert_max_action.to_string(), Scope::Data);
        put("expert_approach", c.expert_approach.clone(), Scope::Data);
        put("noise_seeds", c.noise_seeds.to_string(), Scope::Data);
        put("valid_fraction", c.valid_fraction.to_string(), Scope::Data);
        put("execute", format!("{:?}", self.execute), Scope::Eval);
        put("train_per", format!("{:?}", self.train_per), Scope::Train);
        put("scale", self.scale.clone(), Scope::Train);
        put("steps", format!("{:?}", self.steps), Scope::Train);
        put("epochs", format!("{:?}", self.epochs), Scope::Train);
        put("episodes", self.episodes.to_string(), Scope::Eval);
        put("eval_seed", self.eval_seed.to_string(), Scope::Eval);
        put("split", self.split.clone(), Scope::Eval);
        put("seeds", format!("{:?}", self.seeds), Scope::Nothing);
        put("name", self.name.clone(), Scope::Nothing);
        for v in &self.variants {
            // A plan stored before [fpvnet] existed holds its configs in the old layout: compare
            // them in the current one (same config, same keys).
            let text = Config::from_toml(&v.config, &v.name).map(|c| c.to_toml()).unwrap_or_else(|_| v.config.clone());
            let cfg: serde_json::Value = toml::from_str::<toml::Table>(&text)
                .ok()
                .and_then(|t| serde_json::to_value(t).ok())
                .unwrap_or(serde_json::Value::String(v.config.clone()));
            let mut flat = BTreeMap::new();
            flatten(&format!("variants.{}.config", v.name), &cfg, &mut flat);
            for (k, x) in flat {
                out.insert(k, (x, Scope::Variant(v.name.clone())));
            }
            out.insert(format!("variants.{}.paper", v.name), (format!("{:?}", v.paper), Scope::Nothing));
        }
        out
    }

    /// Refuses `new` in place of `self` (the stored plan) when a changed field would invalidate
    /// work already done: `data` (demos collected), `started(variant)` (a cell of the variant has
    /// a checkpoint), `finished` (a cell was evaluated). The message names every such field with
    /// its old and new value.
    pub fn check_compatible(&self, new: &ResolvedPlan, data: bool, started: &dyn Fn(&str) -> bool, finished: bool) -> Result<()> {
        let (a, b) = (self.fields(), new.fields());
        let mut bad = Vec::new();
        let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        for k in keys {
            let (old, new_v) = (a.get(k), b.get(k));
            if old.map(|x| &x.0) == new_v.map(|x| &x.0) {
                continue;
            }
            let scope = old.or(new_v).map(|x| x.1.clone()).unwrap_or(Scope::Nothing);
            let hit = match &scope {
                Scope::Data => data || started("") || finished,
                Scope::Train => started(""),
                // A variant added or removed touches no finished cell.
                Scope::Variant(v) => old.is_some() && new_v.is_some() && started(v),
                Scope::Eval => finished,
                Scope::Nothing => false,
            };
            if hit {
                let show = |x: Option<&(String, Scope)>| x.map(|x| x.0.clone()).unwrap_or_else(|| "(absent)".into());
                let what = match scope {
                    Scope::Data => "the collected demos",
                    Scope::Train => "the trained cells",
                    Scope::Variant(_) => "this variant's trained cells",
                    Scope::Eval => "the evaluated cells",
                    Scope::Nothing => "",
                };
                bad.push(format!("  {k}: {} -> {} (invalidates {what})", show(old), show(new_v)));
            }
        }
        if !bad.is_empty() {
            bail!(
                "the plan changed in a way that would invalidate finished work in this output folder:\n{}\nrestore the old value(s), or give a new --out",
                bad.join("\n")
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn groups(g: &str) -> Result<Vec<(String, String)>> {
        match g {
            "Drawer" => Ok(vec![("OpenDrawer".into(), "Drawer".into()), ("CloseDrawer".into(), "Drawer".into())]),
            "Stove" => Ok(vec![("TurnOnStove".into(), "Stove".into())]),
            _ => bail!("unknown group {g:?}; groups: Drawer, Stove"),
        }
    }
    fn task(t: &str) -> Result<String> {
        if t == "TurnOnStove" {
            Ok("Stove".into())
        } else {
            bail!("unknown task {t:?}")
        }
    }
    fn plan(extra: &str) -> String {
        format!(
            "name = \"t\"\ngroups = [\"Drawer\", \"Stove\"]\ndemos = 2\nseeds = [0, 1]\nsteps = 5\nepochs_placeholder = 0\nepisodes = 3\n{extra}\n[[variants]]\nname = \"a\"\nconfig = \"configs/tiny.toml\"\nset = {{ fpvnet = {{ embed_dim = 32 }} }}\n[[variants]]\nname = \"b\"\nconfig = \"configs/tiny.toml\"\n[paper_scale]\nepisodes = 50\nepochs = 100\n"
        )
        .replace("epochs_placeholder = 0\n", "")
    }
    fn base() -> &'static Path {
        Path::new(env!("CARGO_MANIFEST_DIR"))
    }

    #[test]
    fn resolves_units_cells_and_overrides() {
        let p = Plan::from_toml(&plan(""), false).unwrap();
        let r = p.resolve(base(), false, &groups, &task).unwrap();
        assert_eq!(r.units.iter().map(|u| u.name.as_str()).collect::<Vec<_>>(), ["Drawer", "Stove"]);
        let cells = r.cells();
        assert_eq!(cells.len(), 2 * 2 * 2);
        assert_eq!((cells[3].variant.as_str(), cells[3].seed, cells[3].unit.as_str()), ("a", 1, "Stove"));
        let cfg = r.cell_config(&cells[3]).unwrap();
        assert_eq!((cfg.name.as_str(), cfg.fpvnet.embed_dim, cfg.train.seed), ("a", 32, 1));
        let paper = Plan::from_toml(&plan(""), true).unwrap();
        assert_eq!((paper.episodes, paper.steps, paper.epochs), (50, None, Some(100)));
        // --paper-scale without paper_config names the missing field.
        let e = paper.resolve(base(), true, &groups, &task).unwrap_err().to_string();
        assert!(e.contains("variants.a") && e.contains("paper_config"), "{e}");
    }

    #[test]
    fn bad_plans_name_the_field() {
        let e = Plan::from_toml(&plan("bogus = 1"), false).unwrap_err().to_string();
        assert!(e.contains("bogus"), "{e}");
        let p = Plan::from_toml(&plan("epochs = 3"), false).unwrap();
        let e = p.resolve(base(), false, &groups, &task).unwrap_err().to_string();
        assert!(e.contains("steps / epochs") && e.contains("both"), "{e}");
        let p = Plan::from_toml(&plan("").replace("\"Stove\"]", "\"Oven\"]"), false).unwrap();
        let e = format!("{:#}", p.resolve(base(), false, &groups, &task).unwrap_err());
        assert!(e.contains("groups") && e.contains("Oven") && e.contains("Drawer, Stove"), "{e}");
        for (extra, field) in [("noise_seeds = 0", "noise_seeds"), ("expert_gain = 1.5", "expert_gain"), ("expert_approach = \"spiral\"", "expert_approach"), ("execute = 0", "execute")] {
            let p = Plan::from_toml(&plan(extra), false).unwrap();
            let e = p.resolve(base(), false, &groups, &task).unwrap_err().to_string();
            assert!(e.starts_with(field), "{extra}: {e}");
        }
        let p = Plan::from_toml(&plan("").replace("embed_dim = 32", "embed_dimm = 32"), false).unwrap();
        let e = format!("{:#}", p.resolve(base(), false, &groups, &task).unwrap_err());
        assert!(e.contains("variants.a") && e.contains("embed_dimm"), "{e}");
    }

    #[test]
    fn compatibility_names_fields_by_scope() {
        let r = Plan::from_toml(&plan(""), false).unwrap().resolve(base(), false, &groups, &task).unwrap();
        let none = |_: &str| false;
        let all = |_: &str| true;
        // More episodes: fine before any cell is evaluated, refused after.
        let mut more = r.clone();
        more.episodes = 4;
        r.check_compatible(&more, true, &all, false).unwrap();
        let e = r.check_compatible(&more, true, &all, true).unwrap_err().to_string();
        assert!(e.contains("episodes: 3 -> 4"), "{e}");
        // A variant's config field: refused only when that variant has started cells.
        let changed = Plan::from_toml(&plan("").replace("embed_dim = 32", "embed_dim = 16"), false).unwrap().resolve(base(), false, &groups, &task).unwrap();
        let only_b = |v: &str| v == "b";
        r.check_compatible(&changed, true, &only_b, false).unwrap();
        let e = r.check_compatible(&changed, true, &all, false).unwrap_err().to_string();
        assert!(e.contains("variants.a.config.fpvnet.embed_dim: 32 -> 16"), "{e}");
        // Demos: refused once data exists.
        let mut d = r.clone();
        d.demos = 3;
        r.check_compatible(&d, false, &none, false).unwrap();
        assert!(r.check_compatible(&d, true, &none, false).unwrap_err().to_string().contains("demos: 2 -> 3"));
        // The expert's style and noise seeds are the demos'; execute is the evaluations'.
        let mut x = r.clone();
        x.collect.noise_seeds = 3;
        x.collect.expert_gain = 0.3;
        let e = r.check_compatible(&x, true, &none, false).unwrap_err().to_string();
        assert!(e.contains("noise_seeds: 1 -> 3") && e.contains("expert_gain: 0.8 -> 0.3"), "{e}");
        let mut x = r.clone();
        x.execute = Some(5);
        r.check_compatible(&x, true, &all, false).unwrap();
        assert!(r.check_compatible(&x, true, &all, true).unwrap_err().to_string().contains("execute: None -> Some(5)"));
        // Adding a seed or a variant touches nothing finished.
        let mut s = r.clone();
        s.seeds.push(7);
        s.variants.push(ResolvedVariant { name: "c".into(), paper: None, config: r.variants[0].config.clone() });
        r.check_compatible(&s, true, &all, true).unwrap();
        assert_ne!(r.fingerprint(), s.fingerprint());
        assert_eq!(r.fingerprint(), r.clone().fingerprint());
    }

    #[cfg(feature = "sim")]
    #[test]
    fn the_defaults_are_collects() {
        assert_eq!(default_expert_gain(), crate::sim::expert::DEFAULT_GAIN);
        assert_eq!(default_valid_fraction(), crate::data::hdf5::DEFAULT_VALID_FRACTION);
    }

    /// A plan.lock.json written before the expert fields existed reads as the defaults its demos
    /// were collected with, so the same plan stays compatible.
    #[test]
    fn locks_without_the_expert_fields_read_as_the_old_defaults() {
        let r = Plan::from_toml(&plan(""), false).unwrap().resolve(base(), false, &groups, &task).unwrap();
        let mut v = serde_json::to_value(&r).unwrap();
        let m = v.as_object_mut().unwrap();
        assert!(m.remove("collect").is_some() && m.remove("execute").is_some());
        let old: ResolvedPlan = serde_json::from_value(v).unwrap();
        assert_eq!(old, r);
        old.check_compatible(&r, true, &|_: &str| true, true).unwrap();
    }

    #[test]
    fn plans_in_the_old_config_layout_resolve_alike() {
        let all = |_: &str| true;
        let new = Plan::from_toml(&plan(""), false).unwrap().resolve(base(), false, &groups, &task).unwrap();
        // `set = { model = { embed_dim = 32 } }`, as plans wrote FPV-Net's sizes before [fpvnet].
        let old_set = plan("").replace("set = { fpvnet = {", "set = { model = {");
        assert!(old_set.contains("set = { model = { embed_dim = 32 } }"), "{old_set}");
        let old = Plan::from_toml(&old_set, false).unwrap().resolve(base(), false, &groups, &task).unwrap();
        assert_eq!(old.variants, new.variants);
        // An override that switches the architecture moves its old-layout keys by the new one.
        let to_dp3 = plan("").replace("set = { fpvnet = { embed_dim = 32 } }", "set = { model = { architecture = \"dp3\", point_mlp = [8] } }");
        let r = Plan::from_toml(&to_dp3, false).unwrap().resolve(base(), false, &groups, &task).unwrap();
        let cfg = r.cell_config(&r.cells()[0]).unwrap();
        assert_eq!((cfg.model.architecture, cfg.dp3.point_mlp.as_slice()), (crate::model::Architecture::Dp3, [8].as_slice()));
        // A plan stored before [fpvnet] existed (its configs with every size in [model]) is the
        // same plan, and a size it changed is still named, at its current place.
        let flat = |text: &str, embed_dim: i64| {
            let mut t: toml::Table = toml::from_str(text).unwrap();
            let Some(toml::Value::Table(mut f)) = t.remove("fpvnet") else { panic!("no [fpvnet] in {text}") };
            f.insert("embed_dim".into(), toml::Value::Integer(embed_dim));
            t.get_mut("model").and_then(|m| m.as_table_mut()).unwrap().extend(f);
            toml::to_string(&t).unwrap()
        };
        let mut stored = new.clone();
        stored.variants[0].config = flat(&new.variants[0].config, 32);
        assert!(!stored.variants[0].config.contains("[fpvnet]"), "{}", stored.variants[0].config);
        assert_eq!(stored.fields(), new.fields());
        stored.check_compatible(&new, true, &all, true).unwrap();
        stored.variants[0].config = flat(&new.variants[0].config, 16);
        let e = stored.check_compatible(&new, true, &all, false).unwrap_err().to_string();
        assert!(e.contains("variants.a.config.fpvnet.embed_dim: 16 -> 32"), "{e}");
    }
}
