//! The study's tables: per variant, success per task, per group and on average with 95% Wilson
//! intervals pooled over every episode of every training seed, the spread of the per-seed rates,
//! and the paper's number beside each where the paper has one (`studies/paper.toml`).

use super::plan::ResolvedPlan;
use crate::eval::{wilson, EpisodeResult};
use anyhow::{anyhow, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// A finished cell: its episodes and what training cost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    /// Variant name.
    pub variant: String,
    /// Training seed.
    pub seed: u64,
    /// Unit (group name or `all`).
    pub unit: String,
    /// Optimiser steps trained.
    pub train_steps: u64,
    /// Mean loss of the last epoch (NaN when none was logged; JSON writes it as null).
    #[serde(deserialize_with = "nan_if_null")]
    pub last_loss: f32,
    /// Wall seconds of training (all sessions of this cell).
    pub train_seconds: f64,
    /// Wall seconds of evaluation.
    pub eval_seconds: f64,
    /// Every evaluated episode.
    pub episodes: Vec<EpisodeResult>,
}

/// One model's numbers in the paper.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperModel {
    /// Display name.
    pub label: String,
    /// Where the numbers come from.
    pub source: String,
    /// Average success rate over the paper's 24 tasks.
    #[serde(default)]
    pub average: Option<f64>,
    /// Per task.
    #[serde(default)]
    pub tasks: BTreeMap<String, f64>,
    /// Per group.
    #[serde(default)]
    pub groups: BTreeMap<String, f64>,
    /// Where `groups` come from, when not from `source`.
    #[serde(default)]
    pub groups_source: Option<String>,
}

/// The paper-numbers file.
#[derive(Clone, Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PaperNumbers {
    /// By key (a variant's `paper`).
    #[serde(default)]
    pub models: BTreeMap<String, PaperModel>,
}

impl PaperNumbers {
    /// Reads `studies/paper.toml`.
    pub fn load(path: &Path) -> Result<PaperNumbers> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the paper's numbers {}", path.display()))?;
        toml::from_str(&text).map_err(|e| anyhow!("{}: {e}", path.display()))
    }

    /// The paper's rate for the plan's `tasks` of a group and where it comes from: the mean of
    /// those tasks' numbers when the paper has them all (right also for a plan with part of a
    /// group), else the paper's number for the whole group.
    fn group(&self, key: &str, group: &str, tasks: &[&str]) -> Option<(f64, String)> {
        let m = self.models.get(key)?;
        if let Some(v) = mean_of(m, tasks) {
            return Some((v, format!("{}, mean of the plan's tasks of the group", m.source)));
        }
        m.groups.get(group).map(|&v| (v, format!("{} (the whole group)", m.groups_source.clone().unwrap_or_else(|| m.source.clone()))))
    }
}

fn mean_of(m: &PaperModel, tasks: &[&str]) -> Option<f64> {
    let vals: Option<Vec<f64>> = tasks.iter().map(|t| m.tasks.get(*t).copied()).collect();
    vals.filter(|v| !v.is_empty()).map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

/// One number of the table: pooled rate with its interval, the per-seed spread, the paper's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    /// Task or group name, or `average`.
    pub name: String,
    /// Successes over all seeds.
    pub successes: usize,
    /// Episodes over all seeds.
    pub episodes: usize,
    /// successes / episodes.
    pub rate: f64,
    /// 95% Wilson interval of the pooled rate.
    pub ci95: (f64, f64),
    /// Rate of each training seed, in the plan's seed order.
    pub seed_rates: Vec<(u64, f64)>,
    /// Mean of the seed rates.
    pub seed_mean: f64,
    /// Sample standard deviation of the seed rates (0 with one seed).
    pub seed_sd: f64,
    /// The paper's rate, when it has one.
    pub paper: Option<f64>,
    /// Where the paper's number comes from.
    pub paper_source: Option<String>,
}

/// One variant's rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VariantReport {
    /// Variant name.
    pub name: String,
    /// Paper model key.
    pub paper_model: Option<String>,
    /// Per task.
    pub tasks: Vec<Stat>,
    /// Per group.
    pub groups: Vec<Stat>,
    /// Over all tasks.
    pub average: Stat,
}

/// The whole study's results.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyReport {
    /// Plan name.
    pub plan: String,
    /// Plan fingerprint.
    pub fingerprint: String,
    /// `cpu` or `paper`.
    pub scale: String,
    /// Evaluation split.
    pub split: String,
    /// Seed of episode 0.
    pub eval_seed: u64,
    /// Episodes per task per cell.
    pub episodes_per_task: usize,
    /// Demos per task.
    pub demos: usize,
    /// Training steps or epochs, in words.
    pub training: String,
    /// Training seeds.
    pub seeds: Vec<u64>,
    /// Group names in order.
    pub groups: Vec<String>,
    /// The variants.
    pub variants: Vec<VariantReport>,
    /// The cells' costs (no episodes: those are in the cells' own files).
    pub cells: Vec<CellCost>,
}

/// What a cell cost and scored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellCost {
    /// Variant.
    pub variant: String,
    /// Seed.
    pub seed: u64,
    /// Unit.
    pub unit: String,
    /// Successes.
    pub successes: usize,
    /// Episodes.
    pub episodes: usize,
    /// Optimiser steps.
    pub train_steps: u64,
    /// Last epoch's mean loss (NaN, written as null, when none was logged).
    #[serde(deserialize_with = "nan_if_null")]
    pub last_loss: f32,
    /// Training seconds.
    pub train_seconds: f64,
    /// Evaluation seconds.
    pub eval_seconds: f64,
}

/// serde_json writes a non-finite float as `null`; read it back as NaN (a cell whose training
/// logged no mean loss, as the Doors cells of session 13's shard 1) instead of refusing the file.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f32, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::NAN))
}

fn stat(name: &str, seeds: &[u64], per_seed: &[(usize, usize)], paper: Option<(f64, String)>) -> Stat {
    let (k, n) = per_seed.iter().fold((0, 0), |(k, n), &(a, b)| (k + a, n + b));
    // Seeds without episodes here (a partial report: a group that only some seeds have reached)
    // have no rate; in a full report every seed has episodes in every statistic.
    let seed_rates: Vec<(u64, f64)> = seeds.iter().zip(per_seed).filter(|(_, &(_, b))| b > 0).map(|(&s, &(a, b))| (s, a as f64 / b as f64)).collect();
    let m = seed_rates.len().max(1) as f64;
    let mean = seed_rates.iter().map(|x| x.1).sum::<f64>() / m;
    let sd = if seed_rates.len() > 1 { (seed_rates.iter().map(|x| (x.1 - mean).powi(2)).sum::<f64>() / (m - 1.0)).sqrt() } else { 0.0 };
    Stat {
        name: name.into(),
        successes: k,
        episodes: n,
        rate: k as f64 / n.max(1) as f64,
        ci95: wilson(k, n),
        seed_rates,
        seed_mean: mean,
        seed_sd: sd,
        paper: paper.as_ref().map(|p| p.0),
        paper_source: paper.map(|p| p.1),
    }
}

impl StudyReport {
    /// Aggregates `cells` (every cell of `plan`, any order); missing cells are an error naming them.
    pub fn build(plan: &ResolvedPlan, cells: &[CellResult], paper: &PaperNumbers) -> Result<StudyReport> {
        Self::build_from(plan, cells, paper, false)
    }

    /// [`StudyReport::build`] for the (seed, unit) pairs that `cells` cover, which need not be
    /// every seed of every unit (`fpv study --merge --partial`: Drawer with both seeds, Doors
    /// with one): each statistic pools the episodes there are and its seed spread is over the
    /// seeds it has. A pair must still hold every variant, so that the variants are compared on
    /// the same episodes; a pair with none is left out.
    pub fn build_partial(plan: &ResolvedPlan, cells: &[CellResult], paper: &PaperNumbers) -> Result<StudyReport> {
        Self::build_from(plan, cells, paper, true)
    }

    fn build_from(plan: &ResolvedPlan, cells: &[CellResult], paper: &PaperNumbers, partial: bool) -> Result<StudyReport> {
        let mut missing = Vec::new();
        for c in plan.cells() {
            let pair_started = cells.iter().any(|r| r.seed == c.seed && r.unit == c.unit);
            if (!partial || pair_started) && !cells.iter().any(|r| r.variant == c.variant && r.seed == c.seed && r.unit == c.unit) {
                missing.push(c.label());
            }
        }
        if !missing.is_empty() {
            anyhow::bail!("{} of {} cells have no result yet: {}", missing.len(), plan.cells().len(), missing.join(", "));
        }
        let mut groups: Vec<String> = Vec::new();
        for (_, g) in &plan.tasks {
            if !groups.contains(g) {
                groups.push(g.clone());
            }
        }
        let mut variants = Vec::new();
        for v in &plan.variants {
            // successes / episodes per (task, seed).
            let count = |pred: &dyn Fn(&EpisodeResult) -> bool| -> Vec<(usize, usize)> {
                plan.seeds
                    .iter()
                    .map(|&s| {
                        cells
                            .iter()
                            .filter(|c| c.variant == v.name && c.seed == s)
                            .flat_map(|c| &c.episodes)
                            .filter(|e| pred(e))
                            .fold((0, 0), |(k, n), e| (k + e.success as usize, n + 1))
                    })
                    .collect()
            };
            let key = v.paper.as_deref();
            let pm = key.and_then(|k| paper.models.get(k));
            let tasks: Vec<Stat> = plan
                .tasks
                .iter()
                .map(|(t, _)| {
                    let p = pm.and_then(|m| m.tasks.get(t).map(|&x| (x, m.source.clone())));
                    stat(t, &plan.seeds, &count(&|e| &e.task == t), p)
                })
                .collect();
            let gstats: Vec<Stat> = groups
                .iter()
                .map(|g| {
                    let names: Vec<&str> = plan.tasks.iter().filter(|t| &t.1 == g).map(|t| t.0.as_str()).collect();
                    let p = key.and_then(|k| paper.group(k, g, &names));
                    stat(g, &plan.seeds, &count(&|e| &e.group == g), p)
                })
                .collect();
            let all: Vec<&str> = plan.tasks.iter().map(|t| t.0.as_str()).collect();
            let avg_paper = pm.and_then(|m| {
                if all.len() == 24 {
                    if let Some(a) = m.average {
                        return Some((a, format!("{} (24-task average)", m.source)));
                    }
                }
                if let Some(a) = mean_of(m, &all) {
                    return Some((a, format!("{}, mean over this plan's tasks", m.source)));
                }
                // Groups weighted by their task counts (every task has the same episodes).
                let mut sum = 0.0;
                for g in &groups {
                    let names: Vec<&str> = plan.tasks.iter().filter(|t| &t.1 == g).map(|t| t.0.as_str()).collect();
                    sum += paper.group(key?, g, &names)?.0 * names.len() as f64;
                }
                Some((sum / all.len() as f64, format!("{}, groups weighted by their task counts", m.groups_source.clone().unwrap_or(m.source.clone()))))
            });
            let per_seed_all = count(&|_| true);
            let mut average = stat("average", &plan.seeds, &per_seed_all, avg_paper);
            if partial {
                // The spread of the average is over the seeds that have every unit: a seed with
                // Drawer alone and one with Drawer and Doors have rates of different things.
                let complete: Vec<u64> = plan.seeds.iter().copied().filter(|&s| plan.units.iter().all(|u| cells.iter().any(|c| c.seed == s && c.unit == u.name))).collect();
                let per_seed: Vec<(usize, usize)> = per_seed_all.into_iter().zip(&plan.seeds).map(|(kn, s)| if complete.contains(s) { kn } else { (0, 0) }).collect();
                let spread = stat("average", &plan.seeds, &per_seed, None);
                (average.seed_rates, average.seed_mean, average.seed_sd) = (spread.seed_rates, spread.seed_mean, spread.seed_sd);
            }
            variants.push(VariantReport { name: v.name.clone(), paper_model: v.paper.clone(), tasks, groups: gstats, average });
        }
        let mut costs = Vec::new();
        for c in plan.cells() {
            if let Some(r) = cells.iter().find(|r| r.variant == c.variant && r.seed == c.seed && r.unit == c.unit) {
                costs.push(CellCost {
                    variant: r.variant.clone(),
                    seed: r.seed,
                    unit: r.unit.clone(),
                    successes: r.episodes.iter().filter(|e| e.success).count(),
                    episodes: r.episodes.len(),
                    train_steps: r.train_steps,
                    last_loss: r.last_loss,
                    train_seconds: r.train_seconds,
                    eval_seconds: r.eval_seconds,
                });
            }
        }
        Ok(StudyReport {
            plan: plan.name.clone(),
            fingerprint: plan.fingerprint(),
            scale: plan.scale.clone(),
            split: plan.split.clone(),
            eval_seed: plan.eval_seed,
            episodes_per_task: plan.episodes,
            demos: plan.demos,
            training: match (plan.steps, plan.epochs) {
                (Some(s), _) => format!("{s} steps"),
                (_, Some(e)) => format!("{e} epochs"),
                _ => String::new(),
            },
            seeds: plan.seeds.clone(),
            groups,
            variants,
            cells: costs,
        })
    }

    /// The tables that do not depend on timing (what a sharded and an unsharded run must agree on).
    pub fn results_json(&self) -> serde_json::Value {
        serde_json::json!({"plan": self.plan, "fingerprint": self.fingerprint, "groups": self.groups, "variants": self.variants})
    }

    /// Markdown: the group table (the paper's figures), the per-task table, the cells' costs.
    pub fn markdown(&self) -> String {
        let pct = |x: f64| format!("{:.1}", 100.0 * x);
        let cellfmt = |s: &Stat| {
            let mut t = format!("{}% [{}–{}]", pct(s.rate), pct(s.ci95.0), pct(s.ci95.1));
            if s.seed_rates.len() > 1 {
                t += &format!(" ±{}", pct(s.seed_sd));
            }
            t += &match s.paper {
                Some(p) => format!(" (paper {}%)", pct(p)),
                None => " (paper –)".into(),
            };
            t
        };
        let mut s = format!(
            "# Study `{}` ({} scale)\n\nPlan fingerprint `{}`. {} demos per task; training: {} per policy, seeds {:?}; {} episodes per task per seed on the `{}` split, scene seeds {}..{}.\n\n\
             Each entry: success rate pooled over all episodes of all seeds [95% Wilson interval], ± the standard deviation of the per-seed rates, and the paper's number (– where the paper has none; sources in study.json).\n\n",
            self.plan,
            self.scale,
            self.fingerprint,
            self.demos,
            self.training,
            self.seeds,
            self.episodes_per_task,
            self.split,
            self.eval_seed,
            self.eval_seed + self.episodes_per_task as u64 - 1
        );
        s += "## By group\n\n| variant |";
        for g in &self.groups {
            s += &format!(" {g} |");
        }
        s += " average |\n| --- |";
        s += &" ---: |".repeat(self.groups.len() + 1);
        s.push('\n');
        for v in &self.variants {
            s += &format!("| {} |", v.name);
            for g in &v.groups {
                s += &format!(" {} |", cellfmt(g));
            }
            s += &format!(" {} |\n", cellfmt(&v.average));
        }
        s += "\n## By task\n\n| task |";
        for v in &self.variants {
            s += &format!(" {} |", v.name);
        }
        s += "\n| --- |";
        s += &" ---: |".repeat(self.variants.len());
        s.push('\n');
        if let Some(first) = self.variants.first() {
            for (i, t) in first.tasks.iter().enumerate() {
                s += &format!("| {} |", t.name);
                for v in &self.variants {
                    s += &format!(" {} |", cellfmt(&v.tasks[i]));
                }
                s.push('\n');
            }
        }
        s += "\n## Cells\n\n| variant | seed | unit | success | train steps | last loss | train s | eval s |\n| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |\n";
        for c in &self.cells {
            s += &format!(
                "| {} | {} | {} | {}/{} | {} | {:.4} | {:.0} | {:.0} |\n",
                c.variant, c.seed, c.unit, c.successes, c.episodes, c.train_steps, c.last_loss, c.train_seconds, c.eval_seconds
            );
        }
        let (tr, ev) = self.cells.iter().fold((0.0, 0.0), |(a, b), c| (a + c.train_seconds, b + c.eval_seconds));
        s += &format!("\nTotal: {:.2} h of training and {:.2} h of evaluation (wall time, summed over cells).\n", tr / 3600.0, ev / 3600.0);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::study::plan::{ResolvedVariant, TrainPer, Unit};

    fn plan() -> ResolvedPlan {
        ResolvedPlan {
            name: "t".into(),
            scale: "cpu".into(),
            tasks: vec![("OpenDrawer".into(), "Drawer".into()), ("CloseDrawer".into(), "Drawer".into())],
            train_per: TrainPer::Group,
            units: vec![Unit { name: "Drawer".into(), tasks: vec!["OpenDrawer".into(), "CloseDrawer".into()] }],
            demos: 2,
            collect_seed: 0,
            image_size: 64,
            points: 512,
            collect: Default::default(),
            execute: None,
            seeds: vec![0, 1],
            steps: Some(3),
            epochs: None,
            episodes: 2,
            eval_seed: 100,
            split: "eval".into(),
            variants: vec![ResolvedVariant { name: "a".into(), paper: Some("m".into()), config: String::new() }],
        }
    }

    fn cell(seed: u64, wins: [bool; 4]) -> CellResult {
        let ep = |task: &str, e: usize, success| EpisodeResult { task: task.into(), group: "Drawer".into(), episode: e, seed: 100 + e as u64, success, steps: 5, ..Default::default() };
        CellResult {
            variant: "a".into(),
            seed,
            unit: "Drawer".into(),
            train_steps: 3,
            last_loss: 1.0,
            train_seconds: 1.0,
            eval_seconds: 1.0,
            episodes: vec![ep("OpenDrawer", 0, wins[0]), ep("OpenDrawer", 1, wins[1]), ep("CloseDrawer", 0, wins[2]), ep("CloseDrawer", 1, wins[3])],
        }
    }

    #[test]
    fn pools_seeds_and_reports_spread_and_paper() {
        let paper: PaperNumbers = toml::from_str("[models.m]\nlabel = \"M\"\nsource = \"Table 1\"\ntasks = { OpenDrawer = 0.5, CloseDrawer = 0.9 }\n").unwrap();
        let cells = [cell(0, [true, true, true, false]), cell(1, [false, false, true, true])];
        let r = StudyReport::build(&plan(), &cells, &paper).unwrap();
        let v = &r.variants[0];
        assert_eq!((v.average.successes, v.average.episodes), (5, 8));
        assert_eq!(v.average.seed_rates, vec![(0, 0.75), (1, 0.5)]);
        assert!((v.average.seed_sd - (0.125f64 * 0.125 * 2.0).sqrt()).abs() < 1e-12);
        assert_eq!(v.average.ci95, wilson(5, 8));
        assert_eq!((v.tasks[0].successes, v.tasks[0].episodes, v.tasks[0].paper), (2, 4, Some(0.5)));
        assert!((v.groups[0].paper.unwrap() - 0.7).abs() < 1e-12, "{:?}", v.groups[0]);
        assert!(v.groups[0].paper_source.as_deref().unwrap().contains("mean of the plan's tasks"));
        let md = r.markdown();
        assert!(md.contains("| a | 62.5% [") && md.contains("(paper 70.0%)"), "{md}");
        // A missing cell is named.
        let e = StudyReport::build(&plan(), &cells[..1], &paper).unwrap_err().to_string();
        assert!(e.contains("a seed 1 Drawer"), "{e}");
    }

    /// `--merge --partial` over (seed, unit) pairs that are not a rectangle: Drawer with both
    /// seeds, Doors with seed 0 only. Each group pools what it has; a pair missing one variant
    /// is still refused.
    #[test]
    fn partial_report_takes_groups_with_different_seeds() {
        let mut p = plan();
        p.tasks.push(("OpenSingleDoor".into(), "Doors".into()));
        p.units.push(Unit { name: "Doors".into(), tasks: vec!["OpenSingleDoor".into()] });
        p.variants.push(ResolvedVariant { name: "b".into(), paper: None, config: String::new() });
        let doors = |variant: &str, wins: [bool; 2]| CellResult {
            variant: variant.into(),
            unit: "Doors".into(),
            episodes: (0..2).map(|e| EpisodeResult { task: "OpenSingleDoor".into(), group: "Doors".into(), episode: e, seed: 100 + e as u64, success: wins[e], steps: 5, ..Default::default() }).collect(),
            ..cell(0, [false; 4])
        };
        let named = |variant: &str, c: CellResult| CellResult { variant: variant.into(), ..c };
        let cells = vec![
            named("a", cell(0, [true, true, true, false])),
            named("a", cell(1, [false, false, true, true])),
            named("b", cell(0, [false; 4])),
            named("b", cell(1, [true; 4])),
            doors("a", [true, false]),
            doors("b", [true, true]),
        ];
        let pairs: Vec<(u64, String)> = cells.iter().map(|c| (c.seed, c.unit.clone())).collect();
        let part = p.covering(&pairs);
        assert_eq!((part.seeds.clone(), part.units.len()), (vec![0, 1], 2));
        assert!(part.name.contains("Drawer seeds [0, 1], Doors seeds [0]"), "{}", part.name);
        assert!(StudyReport::build(&part, &cells, &PaperNumbers::default()).is_err(), "the strict build needs seed 1 of Doors");
        let r = StudyReport::build_partial(&part, &cells, &PaperNumbers::default()).unwrap();
        let a = &r.variants[0];
        assert_eq!((a.groups[0].successes, a.groups[0].episodes, a.groups[0].seed_rates.len()), (5, 8, 2));
        assert_eq!((a.groups[1].successes, a.groups[1].episodes), (1, 2));
        assert_eq!((a.groups[1].seed_rates.clone(), a.groups[1].seed_sd), (vec![(0, 0.5)], 0.0));
        assert_eq!((a.average.successes, a.average.episodes), (6, 10));
        // Only seed 0 has both groups: the average's spread is over it alone.
        assert_eq!((a.average.seed_rates.clone(), a.average.seed_sd), (vec![(0, 4.0 / 6.0)], 0.0));
        // Doors seed 0 without variant b: refused, naming the cell.
        let e = StudyReport::build_partial(&part, &cells[..5], &PaperNumbers::default()).unwrap_err().to_string();
        assert!(e.contains("b seed 0 Doors"), "{e}");
    }

    /// A cell that logged no mean loss (NaN, which JSON writes as null) reads back as NaN: its
    /// shard file still merges.
    #[test]
    fn cell_without_a_loss_round_trips_through_json() {
        let c = CellResult { last_loss: f32::NAN, ..cell(0, [true, false, true, true]) };
        let text = serde_json::to_string(&c).unwrap();
        assert!(text.contains("\"last_loss\":null"), "{text}");
        let back: CellResult = serde_json::from_str(&text).unwrap();
        assert!(back.last_loss.is_nan() && back.episodes == c.episodes && back.train_seconds == c.train_seconds);
    }

    /// `--merge --partial`: the finished shards' cells give the table of the seeds they cover;
    /// the plain merge still refuses the missing shard, and so does any merge of another plan.
    #[test]
    fn partial_merge_reports_the_finished_shards() {
        use crate::study::merge::{merge_study, StudyShardFile};
        use crate::study::Shard;
        let paper = PaperNumbers::default();
        let p = plan();
        let dir = std::env::temp_dir().join(format!("fpvnet-partial-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let put = |plan: &ResolvedPlan, name: &str| {
            // Cell 0 of [seed 0, seed 1] is seed 0's: shard 0/2.
            let f = StudyShardFile { fingerprint: plan.fingerprint(), plan: plan.clone(), shard: Shard::new(0, 2).unwrap(), cells: vec![cell(0, [true, false, true, true])] };
            let path = dir.join(name);
            std::fs::write(&path, serde_json::to_string(&f).unwrap()).unwrap();
            path
        };
        let f = put(&p, "shard-0-of-2.json");
        let e = merge_study(std::slice::from_ref(&f), &p, false).unwrap_err().to_string();
        assert!(e.contains("shard 1/2 is missing"), "{e}");
        let cells = merge_study(std::slice::from_ref(&f), &p, true).unwrap();
        let part = p.covering(&cells.iter().map(|c| (c.seed, c.unit.clone())).collect::<Vec<_>>());
        assert_eq!(part.seeds, vec![0]);
        assert!(part.name.contains("partial: 1 of 1 units; Drawer seeds [0]; plan seeds [0, 1]"), "{}", part.name);
        let r = StudyReport::build(&part, &cells, &paper).unwrap();
        assert_eq!((r.variants[0].average.successes, r.variants[0].average.episodes), (3, 4));
        assert_eq!(r.seeds, vec![0]);
        // Covering every seed and unit is the plan itself.
        assert_eq!(p.covering(&[(0, "Drawer".into()), (1, "Drawer".into())]), p);
        let other = ResolvedPlan { episodes: 3, ..plan() };
        let g = put(&other, "shard-0-of-2.other.json");
        let e = merge_study(&[g], &p, true).unwrap_err().to_string();
        assert!(e.contains("another plan") && e.contains("episodes"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
