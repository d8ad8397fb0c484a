//! `results.json` (schema `h2r.results.v1`, DESIGN.md §4) and atomic file writes.

use serde::{Deserialize, Serialize};

use crate::eval_run::HumanVideoSource;
use crate::metrics::{round4, wilson95};
use crate::runner::EpisodeResult;

pub const SCHEMA: &str = "h2r.results.v1";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub task: String,
    pub axis: String,
    /// The glyph of a writing row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub glyph: Option<String>,
    /// The paper's table group the row counts towards (suites only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub group: Option<String>,
    pub episodes: u32,
    pub successes: u32,
    pub success_rate: f64,
    pub ci95: [f64; 2],
    /// Episodes whose goal held at some frame (not necessarily at the end).
    #[serde(default)]
    pub successes_once: u32,
}

/// A group of rows pooled (Table 1's columns, Table 2's rows).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupRow {
    pub group: String,
    pub episodes: u32,
    pub successes: u32,
    pub success_rate: f64,
    pub ci95: [f64; 2],
}

impl Row {
    #[must_use]
    pub fn new(task: &str, axis: &str, episodes: u32, successes: u32) -> Self {
        let [lo, hi] = wilson95(successes, episodes);
        Self {
            task: task.into(),
            axis: axis.into(),
            glyph: None,
            group: None,
            episodes,
            successes,
            success_rate: if episodes == 0 { 0.0 } else { round4(f64::from(successes) / f64::from(episodes)) },
            ci95: [round4(lo), round4(hi)],
            successes_once: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Overall {
    pub episodes: u32,
    pub successes: u32,
    pub success_rate: f64,
    pub ci95: [f64; 2],
}

/// Where a run's numbers come from: everything besides the episodes that a reader needs to trust
/// and reproduce them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunMeta {
    pub policy: String,
    /// Whether the policy read privileged simulator state.
    pub privileged: bool,
    pub suite: String,
    pub seed: u64,
    /// The episode set the run drew from (all shards together).
    pub episode_set: EpisodeSetInfo,
    /// The graphics adapter that rendered the frames ("none" when nothing was rendered).
    pub adapter: String,
    /// Hash of the policy's checkpoint file; `None` for policies without weights (scripted).
    pub policy_checkpoint: Option<String>,
    /// `i/N` for one shard of a run; absent for a whole run (and a merge of all its shards).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<String>,
    /// A control run's source of the human videos (`--human-video`); absent: each episode's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub human_video: Option<HumanVideoSource>,
    /// `--execute N`: actions of each chunk executed before planning again; absent: whole chunks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub execute: Option<usize>,
}

/// Identifies an episode set: its name, its size and a hash of every episode spec in order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSetInfo {
    /// The suite's committed set (`assets/episodes/<suite>.jsonl`), or `sampled` when the run drew
    /// its own (another seed or count, one task).
    pub name: String,
    pub episodes: u32,
    /// FNV-1a 64 of the specs' JSON lines, hex.
    pub hash: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub schema: String,
    pub harness_version: String,
    /// The git commit the `h2r` binary was built from (`-dirty` with uncommitted changes, as far as
    /// the build could tell).
    pub git_commit: String,
    pub policy: String,
    /// Whether the policy read privileged simulator state.
    pub privileged: bool,
    pub suite: String,
    pub seed: u64,
    pub episode_set: EpisodeSetInfo,
    pub adapter: String,
    pub policy_checkpoint: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<String>,
    /// A control run's source of the human videos (`--human-video`); absent: each episode's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub human_video: Option<HumanVideoSource>,
    /// `--execute N` (absent: whole chunks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub execute: Option<usize>,
    pub rows: Vec<Row>,
    /// Rows pooled by group, in the order groups first appear (suites only).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub groups: Vec<GroupRow>,
    pub overall: Overall,
    /// Failure reasons and their counts, sorted by reason.
    pub failures: Vec<(String, u32)>,
}

/// The git commit this binary was built from.
pub const GIT_COMMIT: &str = env!("H2R_GIT_COMMIT");

impl Results {
    /// Aggregates episode results into rows by (task, axis, glyph). Without groups (`groups[i]` for
    /// `episodes[i]`, all `None`) rows are sorted; with groups they keep the order they first appear
    /// in and groups are pooled.
    #[must_use]
    pub fn from_episodes(meta: &RunMeta, episodes: &[EpisodeResult], groups: &[Option<String>]) -> Self {
        type Key = (String, String, Option<String>);
        let key = |e: &EpisodeResult| -> Key {
            (e.spec.task.0.clone(), e.spec.axis.as_str().to_string(), e.spec.glyph.clone())
        };
        let grouped = groups.iter().any(Option::is_some);
        let mut keys: Vec<(Key, Option<String>)> = Vec::new();
        for (e, g) in episodes.iter().zip(groups) {
            let k = key(e);
            if !keys.iter().any(|(q, _)| *q == k) {
                keys.push((k, g.clone()));
            }
        }
        if !grouped {
            keys.sort();
        }
        let rows: Vec<Row> = keys
            .iter()
            .map(|((t, a, gl), g)| {
                let sel: Vec<&EpisodeResult> =
                    episodes.iter().filter(|e| key(e) == (t.clone(), a.clone(), gl.clone())).collect();
                let mut r = Row::new(t, a, sel.len() as u32, sel.iter().filter(|e| e.success).count() as u32);
                r.glyph = gl.clone();
                r.group = g.clone();
                r.successes_once = sel.iter().filter(|e| e.success_once).count() as u32;
                r
            })
            .collect();
        let mut group_rows: Vec<GroupRow> = Vec::new();
        for r in &rows {
            let Some(g) = &r.group else { continue };
            match group_rows.iter_mut().find(|x| x.group == *g) {
                Some(x) => {
                    x.episodes += r.episodes;
                    x.successes += r.successes;
                }
                None => group_rows.push(GroupRow {
                    group: g.clone(),
                    episodes: r.episodes,
                    successes: r.successes,
                    success_rate: 0.0,
                    ci95: [0.0, 1.0],
                }),
            }
        }
        for x in &mut group_rows {
            let r = Row::new("", "", x.episodes, x.successes);
            x.success_rate = r.success_rate;
            x.ci95 = r.ci95;
        }
        let n = episodes.len() as u32;
        let s = episodes.iter().filter(|e| e.success).count() as u32;
        let r = Row::new("", "", n, s);
        let mut reasons: Vec<String> =
            episodes.iter().filter_map(|e| e.failure.as_ref().map(|f| f.category().to_string())).collect();
        reasons.sort();
        let mut failures: Vec<(String, u32)> = Vec::new();
        for r in reasons {
            match failures.last_mut() {
                Some((last, c)) if *last == r => *c += 1,
                _ => failures.push((r, 1)),
            }
        }
        Self {
            schema: SCHEMA.into(),
            harness_version: env!("CARGO_PKG_VERSION").into(),
            git_commit: GIT_COMMIT.into(),
            policy: meta.policy.clone(),
            privileged: meta.privileged,
            suite: meta.suite.clone(),
            seed: meta.seed,
            episode_set: meta.episode_set.clone(),
            adapter: meta.adapter.clone(),
            policy_checkpoint: meta.policy_checkpoint.clone(),
            shard: meta.shard.clone(),
            human_video: meta.human_video,
            execute: meta.execute,
            rows,
            groups: group_rows,
            overall: Overall { episodes: n, successes: s, success_rate: r.success_rate, ci95: r.ci95 },
            failures,
        }
    }

    /// The success table printed on stdout.
    #[must_use]
    pub fn table(&self) -> String {
        let pct = |x: f64| format!("{:5.1}%", x * 100.0);
        let mut s = format!(
            "{:<26} {:<11} {:>8} {:>9} {:>8}  {:<17}\n",
            "task", "axis", "episodes", "successes", "success", "95% CI (Wilson)"
        );
        for r in &self.rows {
            let name = match &r.glyph {
                Some(g) => format!("{} [{g}]", r.task),
                None => r.task.clone(),
            };
            s += &format!(
                "{:<26} {:<11} {:>8} {:>9} {:>8}  [{}, {}]\n",
                name,
                r.axis,
                r.episodes,
                r.successes,
                pct(r.success_rate),
                pct(r.ci95[0]),
                pct(r.ci95[1])
            );
        }
        for g in &self.groups {
            s += &format!(
                "{:<26} {:<11} {:>8} {:>9} {:>8}  [{}, {}]\n",
                format!("group {}", g.group),
                "",
                g.episodes,
                g.successes,
                pct(g.success_rate),
                pct(g.ci95[0]),
                pct(g.ci95[1])
            );
        }
        let o = &self.overall;
        s += &format!(
            "{:<26} {:<11} {:>8} {:>9} {:>8}  [{}, {}]\n",
            "overall",
            "",
            o.episodes,
            o.successes,
            pct(o.success_rate),
            pct(o.ci95[0]),
            pct(o.ci95[1])
        );
        if !self.failures.is_empty() {
            let list: Vec<String> = self.failures.iter().map(|(r, c)| format!("{r} ×{c}")).collect();
            s += &format!("failures: {}\n", list.join(", "));
        }
        s
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::failure::Failure;
    use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};

    fn episode(task: &str, axis: Axis, index: u32, failure: Option<Failure>, once: bool) -> EpisodeResult {
        let t = load_task(&tasks_dir(), task).unwrap();
        let spec = EpisodeSpec::sample(&t, axis, index, 0).unwrap();
        EpisodeResult {
            index,
            spec,
            success: failure.is_none(),
            success_once: once || failure.is_none(),
            predicates: Vec::new(),
            frames: 10,
            duration_s: 1.0 / 3.0,
            failure,
            retrieved: None,
        }
    }

    fn meta() -> RunMeta {
        RunMeta {
            policy: "scripted".into(),
            privileged: true,
            suite: "single_task".into(),
            seed: 0,
            episode_set: EpisodeSetInfo { name: "sampled".into(), episodes: 5, hash: "0".into() },
            adapter: "none".into(),
            policy_checkpoint: None,
            shard: None,
            human_video: None,
            execute: None,
        }
    }

    #[test]
    fn rows_count_successes_per_task_and_axis_with_wilson_intervals() {
        let eps = vec![
            episode("push_box", Axis::Seen, 0, None, false),
            episode("pick_place_cube", Axis::Seen, 0, Some(Failure::Timeout), true),
            episode("push_box", Axis::Seen, 1, Some(Failure::GoalNotMet), false),
            episode("push_box", Axis::Position, 0, None, false),
            episode("pick_place_cube", Axis::Seen, 1, Some(Failure::Timeout), false),
        ];
        let r = Results::from_episodes(&meta(), &eps, &[None, None, None, None, None]);
        // Ungrouped rows are sorted by (task, axis).
        let keys: Vec<(&str, &str, u32, u32, u32)> = r
            .rows
            .iter()
            .map(|x| (x.task.as_str(), x.axis.as_str(), x.episodes, x.successes, x.successes_once))
            .collect();
        assert_eq!(
            keys,
            vec![
                ("pick_place_cube", "seen", 2, 0, 1),
                ("push_box", "position", 1, 1, 1),
                ("push_box", "seen", 2, 1, 1)
            ]
        );
        assert_eq!(r.rows[2].ci95, wilson95(1, 2).map(round4));
        assert_eq!((r.overall.episodes, r.overall.successes), (5, 2));
        assert!((r.overall.success_rate - 0.4).abs() < 1e-12);
        // Failures by category, sorted, counted.
        assert_eq!(r.failures, vec![("goal_not_met".to_string(), 1), ("timeout".to_string(), 2)]);
        assert!(r.table().contains("failures: goal_not_met ×1, timeout ×2"), "{}", r.table());
        assert!(r.groups.is_empty());
    }

    #[test]
    fn grouped_rows_keep_their_order_and_pool_into_groups() {
        let eps = vec![
            episode("push_box", Axis::Seen, 0, None, false),
            episode("pick_place_cube", Axis::Seen, 0, Some(Failure::Timeout), false),
            episode("push_box", Axis::Seen, 1, None, false),
        ];
        let g = |s: &str| Some(s.to_string());
        let r = Results::from_episodes(&meta(), &eps, &[g("push_pull"), g("pick_place"), g("push_pull")]);
        let order: Vec<&str> = r.rows.iter().map(|x| x.task.as_str()).collect();
        assert_eq!(order, vec!["push_box", "pick_place_cube"]);
        let groups: Vec<(&str, u32, u32)> =
            r.groups.iter().map(|x| (x.group.as_str(), x.episodes, x.successes)).collect();
        assert_eq!(groups, vec![("push_pull", 2, 2), ("pick_place", 1, 0)]);
        assert_eq!(r.groups[0].ci95, wilson95(2, 2).map(round4));
    }

    #[test]
    fn results_round_trip_through_json() {
        let eps = vec![episode("push_box", Axis::Seen, 0, Some(Failure::Policy("x: y".into())), false)];
        let r = Results::from_episodes(&meta(), &eps, &[None]);
        let back: Results = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(back, r);
        assert_eq!(r.failures, vec![("policy_error".to_string(), 1)]);
        let line = serde_json::to_string(&eps[0]).unwrap();
        assert!(line.contains("\"failure\":\"policy_error: x: y\""), "{line}");
        assert_eq!(serde_json::from_str::<EpisodeResult>(&line).unwrap(), eps[0]);
    }
}
