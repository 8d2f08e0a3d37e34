//! Evaluation: rollouts of a trained policy in the kitchen (feature `sim`), success rates with
//! 95% Wilson intervals per task and per group, as a table (stdout), Markdown, JSON and a bar
//! chart PNG, plus a GIF of the first episode of each task.

#[cfg(feature = "sim")]
pub mod rollout;

use serde::{Deserialize, Serialize};

/// The 95% Wilson score interval of `k` successes in `n` trials.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054f64;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * ((p * (1.0 - p) / n) + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Outcome of one task's rollouts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    /// Task name.
    pub task: String,
    /// Training group.
    pub group: String,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that met the success predicate.
    pub successes: usize,
    /// Mean control steps per episode.
    pub mean_steps: f64,
    /// Every episode, in the order run (absent in reports written before 2026-12-16).
    #[serde(default)]
    pub details: Vec<EpisodeResult>,
}

/// One evaluated episode: what eval and study shards exchange, so that a table merged from
/// shards is computed from exactly the numbers an unsharded run sees.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Task name.
    pub task: String,
    /// Training group of the task.
    pub group: String,
    /// Episode index within the task (its scene seed is the first seed + this).
    pub episode: usize,
    /// Scene seed of the episode.
    pub seed: u64,
    /// Whether the success predicate was met.
    pub success: bool,
    /// Control steps taken.
    pub steps: usize,
    /// Where a failure stopped, measured by a noise-free shadow of the task's scripted expert
    /// that follows the states the policy reaches but never acts: the script's stage at the end
    /// (0-based; `stages` when it had finished). Fields below default to 0 / none in shards
    /// written before they existed.
    #[serde(default)]
    pub stage: usize,
    /// Stages in the expert's script.
    #[serde(default)]
    pub stages: usize,
    /// Distance (m) from the hand to that stage's target at the end (None when finished).
    #[serde(default)]
    pub target_dist: Option<f64>,
    /// How far the policy's states got through the script by the script's own conditions: the
    /// stages finished before any stage ran out of its steps (`stage` alone cannot say it: a
    /// stage that times out hands over to the next, so a hand that never came near a drawer
    /// handle still ends a 250-step episode in stage 3). `None` in files written before it.
    #[serde(default)]
    pub reached: Option<usize>,
    /// The hand's closest approach (m) to the position target of the first stage not reached
    /// (None when every stage was, or in older files).
    #[serde(default)]
    pub reach_dist: Option<f64>,
    /// Root mean square difference between the policy's motion commands and the shadow expert's
    /// (in the training demos' style when they record it), in action units ([-1, 1] per component), over the episode.
    #[serde(default)]
    pub action_rmse: f64,
    /// Fraction of steps whose gripper command (open / close) agreed with the expert's.
    #[serde(default)]
    pub gripper_agreement: f64,
    /// The episode's instruction (which fixture it asked for: a failure table can then tell a
    /// policy that ignores "left" / "right" from one that misses the right handle).
    #[serde(default)]
    pub instruction: String,
}

impl TaskResult {
    /// Success rate in [0, 1].
    pub fn rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
}

/// A whole evaluation: per-task results and their group aggregates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Model name (config name).
    pub model: String,
    /// Evaluation split.
    pub split: String,
    /// First scene seed.
    pub seed: u64,
    /// Per task, in the order evaluated.
    pub tasks: Vec<TaskResult>,
}

/// One row of the table: a task, a group or the total.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Row {
    /// Task or group name.
    pub name: String,
    /// Episodes.
    pub episodes: usize,
    /// Successes.
    pub successes: usize,
    /// Rate.
    pub rate: f64,
    /// 95% Wilson interval.
    pub ci95: (f64, f64),
}

fn row(name: &str, k: usize, n: usize) -> Row {
    Row { name: name.into(), episodes: n, successes: k, rate: k as f64 / n.max(1) as f64, ci95: wilson(k, n) }
}

impl Report {
    /// The report of `episodes` of the tasks `(task, group)` in that order; episodes are summed in
    /// (task, episode) order whatever order they come in, so any split into shards gives the same
    /// numbers, bit for bit.
    pub fn from_episodes(model: &str, split: &str, seed: u64, tasks: &[(String, String)], episodes: &[EpisodeResult]) -> Report {
        let mut sorted: Vec<&EpisodeResult> = episodes.iter().collect();
        let pos = |t: &str| tasks.iter().position(|(n, _)| n == t).unwrap_or(usize::MAX);
        sorted.sort_by_key(|e| (pos(&e.task), e.episode));
        let mut out: Vec<TaskResult> = tasks
            .iter()
            .map(|(t, g)| TaskResult { task: t.clone(), group: g.clone(), episodes: 0, successes: 0, mean_steps: 0.0, details: Vec::new() })
            .collect();
        for e in sorted {
            if let Some(r) = out.iter_mut().find(|r| r.task == e.task) {
                r.episodes += 1;
                r.successes += e.success as usize;
                r.mean_steps += e.steps as f64;
                r.details.push(e.clone());
            }
        }
        for r in &mut out {
            r.mean_steps /= r.episodes.max(1) as f64;
        }
        Report { model: model.into(), split: split.into(), seed, tasks: out }
    }

    /// Rows: each task, then each group (in order of first appearance), then the average.
    pub fn rows(&self) -> (Vec<Row>, Vec<Row>, Row) {
        let tasks: Vec<Row> = self.tasks.iter().map(|t| row(&t.task, t.successes, t.episodes)).collect();
        let mut groups: Vec<(String, usize, usize)> = Vec::new();
        for t in &self.tasks {
            match groups.iter_mut().find(|g| g.0 == t.group) {
                Some(g) => {
                    g.1 += t.successes;
                    g.2 += t.episodes;
                }
                None => groups.push((t.group.clone(), t.successes, t.episodes)),
            }
        }
        let groups = groups.iter().map(|(g, k, n)| row(g, *k, *n)).collect();
        let (k, n) = self.tasks.iter().fold((0, 0), |(k, n), t| (k + t.successes, n + t.episodes));
        (tasks, groups, row("average", k, n))
    }

    /// Success by instruction, for the tasks whose episodes asked for more than one thing ("open
    /// the left drawer" / "open the right drawer"): a policy that ignores the instruction shows up
    /// as one strong and one weak row (EXPERIMENTS.md, sessions 16-20). Rows are named
    /// `task: "instruction"`, in order of first appearance; empty when every task has one instruction.
    pub fn instruction_rows(&self) -> Vec<Row> {
        let mut out = Vec::new();
        for t in &self.tasks {
            let mut seen: Vec<(&str, usize, usize)> = Vec::new();
            for e in &t.details {
                match seen.iter_mut().find(|s| s.0 == e.instruction) {
                    Some(s) => {
                        s.1 += e.success as usize;
                        s.2 += 1;
                    }
                    None => seen.push((&e.instruction, e.success as usize, 1)),
                }
            }
            if seen.len() > 1 {
                out.extend(seen.iter().map(|(i, k, n)| row(&format!("{}: {i:?}", t.task), *k, *n)));
            }
        }
        out
    }

    /// A Markdown table like the paper's Table 1 (rates in percent with the 95% interval).
    pub fn markdown(&self) -> String {
        let (tasks, groups, total) = self.rows();
        let mut s = format!(
            "Model `{}`, split `{}`, first scene seed {}.\n\n| task / group | success | 95% CI | episodes |\n| --- | ---: | :---: | ---: |\n",
            self.model, self.split, self.seed
        );
        let line = |r: &Row, bold: bool| {
            let name = if bold { format!("**{}**", r.name) } else { r.name.clone() };
            format!("| {name} | {:.1}% | {:.1}–{:.1}% | {} |\n", 100.0 * r.rate, 100.0 * r.ci95.0, 100.0 * r.ci95.1, r.episodes)
        };
        for r in &tasks {
            s += &line(r, false);
        }
        for r in &groups {
            s += &line(r, true);
        }
        s += &line(&total, true);
        let by = self.instruction_rows();
        if !by.is_empty() {
            s += "\n## By instruction\n\n| task: instruction | success | 95% CI | episodes |\n| --- | ---: | :---: | ---: |\n";
            for r in &by {
                s += &line(r, false);
            }
        }
        s
    }

    /// Where the failed episodes stopped: per task, a line per failure with the expert script's
    /// stage and the hand's distance to that stage's target (empty when nothing failed or the
    /// report has no per-episode details).
    pub fn failures(&self) -> String {
        let mut s = String::new();
        for t in &self.tasks {
            let fails: Vec<&EpisodeResult> = t.details.iter().filter(|e| !e.success).collect();
            if fails.is_empty() {
                continue;
            }
            // Files from before `reached` existed say only where the script stood at the end.
            let by_reached = fails.iter().all(|e| e.reached.is_some());
            let mut hist = vec![0usize; fails[0].stages + 1];
            for e in &fails {
                if let Some(h) = hist.get_mut(if by_reached { e.reached.unwrap_or(0) } else { e.stage }) {
                    *h += 1;
                }
            }
            let hist: Vec<String> = hist.iter().enumerate().filter(|(_, &n)| n > 0).map(|(i, n)| format!("{i}: {n}")).collect();
            let what = if by_reached { "stages of the expert's script reached" } else { "expert stage at the end" };
            s += &format!("{}: {} failures; {what} ({} stages): {}\n", t.task, fails.len(), fails[0].stages, hist.join(", "));
            for e in fails {
                let dist = e.target_dist.map_or("-".to_string(), |d| format!("{d:.3} m"));
                let reached = match (e.reached, e.reach_dist) {
                    (Some(r), Some(d)) => format!("reached {r}/{}, closest {d:.3} m to stage {r}'s target; ", e.stages),
                    (Some(r), None) => format!("reached {r}/{}; ", e.stages),
                    _ => String::new(),
                };
                s += &format!(
                    "  seed {} ({:?}): {reached}at the end stage {}/{}, {dist} from its target, action rmse {:.3}, gripper agreement {:.0}%\n",
                    e.seed,
                    e.instruction,
                    e.stage,
                    e.stages,
                    e.action_rmse,
                    100.0 * e.gripper_agreement
                );
            }
        }
        s
    }

    /// A plain aligned table for the terminal.
    pub fn table(&self) -> String {
        let (tasks, groups, total) = self.rows();
        let by = self.instruction_rows();
        let width = tasks.iter().chain(&groups).chain(&by).map(|r| r.name.len()).max().unwrap_or(4).max(12);
        let mut s = format!("{:<width$}  {:>8}  {:>15}  {:>8}\n", "task", "success", "95% CI", "episodes");
        let line = |r: &Row| {
            format!(
                "{:<width$}  {:>7.1}%  {:>6.1}% - {:>4.1}%  {:>8}\n",
                r.name,
                100.0 * r.rate,
                100.0 * r.ci95.0,
                100.0 * r.ci95.1,
                r.episodes
            )
        };
        for r in &tasks {
            s += &line(r);
        }
        s += &"-".repeat(width + 38);
        s.push('\n');
        for r in groups.iter().chain(std::iter::once(&total)) {
            s += &line(r);
        }
        if !by.is_empty() {
            s += &"-".repeat(width + 38);
            s.push('\n');
            for r in &by {
                s += &line(r);
            }
        }
        s
    }

    /// JSON with the per-task results and the computed rows.
    pub fn json(&self) -> serde_json::Value {
        let (tasks, groups, total) = self.rows();
        let by_instruction = self.instruction_rows();
        serde_json::json!({"model": self.model, "split": self.split, "seed": self.seed, "results": self.tasks, "tasks": tasks, "groups": groups, "average": total, "by_instruction": by_instruction})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 8/10: the Wilson 95% interval is [0.4902, 0.9433] (standard tables).
        let (lo, hi) = wilson(8, 10);
        assert!((lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson(0, 20);
        assert!(lo == 0.0 && (hi - 0.1611).abs() < 1e-3, "{lo} {hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    #[test]
    fn report_aggregates_groups() {
        let t = |task: &str, group: &str, k, n| TaskResult { task: task.into(), group: group.into(), episodes: n, successes: k, mean_steps: 10.0, details: Vec::new() };
        let r = Report { model: "m".into(), split: "eval".into(), seed: 1000, tasks: vec![t("OpenDrawer", "Drawer", 3, 4), t("CloseDrawer", "Drawer", 4, 4), t("TurnOnStove", "Stove", 0, 4)] };
        let (tasks, groups, total) = r.rows();
        assert_eq!(tasks.len(), 3);
        assert_eq!((groups[0].name.as_str(), groups[0].successes, groups[0].episodes), ("Drawer", 7, 8));
        assert_eq!((total.successes, total.episodes), (7, 12));
        let md = r.markdown();
        assert!(md.contains("| OpenDrawer | 75.0% |") && md.contains("| **Drawer** | 87.5% |"), "{md}");
        assert!(r.table().contains("average"));
        assert_eq!(r.json()["average"]["successes"], 7);
        assert!(r.instruction_rows().is_empty() && !md.contains("By instruction"), "no episode details: no instruction rows");
    }

    #[test]
    fn success_is_split_by_instruction_where_a_task_has_several() {
        let ep = |task: &str, i: usize, ok: bool, instr: &str| EpisodeResult {
            task: task.into(),
            group: "Drawer".into(),
            episode: i,
            success: ok,
            instruction: instr.into(),
            ..Default::default()
        };
        let (l, r) = ("open the left drawer", "open the right drawer");
        let eps = vec![ep("OpenDrawer", 0, true, l), ep("OpenDrawer", 1, false, r), ep("OpenDrawer", 2, true, l), ep("OpenDrawer", 3, true, r), ep("CloseDrawer", 0, true, "close it")];
        let tasks = [("OpenDrawer".to_string(), "Drawer".to_string()), ("CloseDrawer".to_string(), "Drawer".to_string())];
        let rep = Report::from_episodes("m", "eval", 0, &tasks, &eps);
        let by = rep.instruction_rows();
        // CloseDrawer has one instruction: no rows for it.
        let got: Vec<(&str, usize, usize)> = by.iter().map(|r| (r.name.as_str(), r.successes, r.episodes)).collect();
        assert_eq!(got, [("OpenDrawer: \"open the left drawer\"", 2, 2), ("OpenDrawer: \"open the right drawer\"", 1, 2)]);
        let md = rep.markdown();
        assert!(md.contains("## By instruction") && md.contains("| OpenDrawer: \"open the right drawer\" | 50.0% |"), "{md}");
        let table = rep.table();
        assert!(table.lines().any(|l| l.starts_with("OpenDrawer: \"open the left drawer\"") && l.contains("100.0%")), "{table}");
        assert_eq!(rep.json()["by_instruction"][1]["successes"], 1);
    }
}
