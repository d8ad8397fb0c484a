//! Reports of finished runs: `report.md` in the paper's Table 1 / Table 2 layout with Wilson 95 %
//! intervals and the paper's figures beside ours, `report.csv`, and a bar chart (`chart.svg`,
//! `chart.png`) of success per row with interval whiskers, one colour per policy. `h2r eval` writes
//! them for its run; `h2r report DIR...` lays several runs side by side.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::chart::{BarChart, Series};
use h2r_types::fsutil::write_atomic;

use crate::results::{Results, Row, SCHEMA};

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable1 {
    pub caption: String,
    pub groups: Vec<String>,
    pub labels: Vec<String>,
    pub rows: Vec<PaperTable1Row>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable1Row {
    pub policy: String,
    pub values: Vec<f64>,
    pub average: f64,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable2 {
    pub caption: String,
    pub policies: Vec<String>,
    pub rows: Vec<PaperTable2Row>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable2Row {
    pub group: String,
    pub label: String,
    pub values: Vec<f64>,
}

/// The paper's reported success rates (`assets/paper/results.toml`).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperFigures {
    pub table1: PaperTable1,
    pub table2: PaperTable2,
    /// Our policy name → the paper's name for it.
    #[serde(default)]
    pub policies: std::collections::BTreeMap<String, String>,
    #[serde(default)]
    pub aliases: std::collections::BTreeMap<String, String>,
}

impl PaperFigures {
    pub fn load(path: &Path) -> Result<Self> {
        let p: Self = h2r_types::tomlfile::load(path)?;
        if p.table1.groups.len() != p.table1.labels.len()
            || p.table1.rows.iter().any(|r| r.values.len() != p.table1.groups.len())
        {
            bail!("{}: table1: every row needs one value per group", path.display());
        }
        if p.table2.rows.iter().any(|r| r.values.len() != p.table2.policies.len()) {
            bail!("{}: table2: every row needs one value per policy", path.display());
        }
        Ok(p)
    }

    pub fn bundled() -> Result<Self> {
        Self::load(&h2r_sim::assets_dir().join("paper").join("results.toml"))
    }

    /// The paper's Human2Robot figure (%) for a suite group, if it reports one.
    #[must_use]
    pub fn h2r(&self, group: &str) -> Option<f64> {
        self.value("H2R", group)
    }

    /// The paper's figure (%) of its method `paper_name` for a suite group: its Table 1 row or its
    /// Table 2 column.
    #[must_use]
    pub fn value(&self, paper_name: &str, group: &str) -> Option<f64> {
        let g = self.aliases.get(group).map_or(group, String::as_str);
        if let Some(i) = self.table1.groups.iter().position(|x| x == g) {
            return self.table1.rows.iter().find(|r| r.policy == paper_name).map(|r| r.values[i]);
        }
        let col = self.table2.policies.iter().position(|p| p == paper_name)?;
        self.table2.rows.iter().find(|r| r.group == g).map(|r| r.values[col])
    }

    /// The paper's name for the run's method: its own row for a learned policy the paper reports,
    /// H2R's (the target) for a privileged reference; `None` for others.
    #[must_use]
    pub fn paper_name(&self, r: &Results) -> Option<&str> {
        if r.privileged {
            Some("H2R")
        } else {
            self.policies.get(&r.policy).map(String::as_str)
        }
    }

    /// `(paper's name, figure)` beside the run's cell of `group`.
    #[must_use]
    pub fn beside(&self, r: &Results, group: &str) -> Option<(&str, f64)> {
        let name = self.paper_name(r)?;
        self.value(name, group).map(|v| (name, v))
    }
}

/// The reference whose rate is the ceiling of a learned policy's: the privileged `retarget`
/// policy, which replays the same human demonstration through the teleoperation alignment.
pub const CEILING_POLICY: &str = "retarget";

/// The ceiling run for `r` among `runs`: `retarget` on the same episode set (suite, seed, hash).
fn ceiling_run<'a>(r: &Results, runs: &'a [Results]) -> Option<&'a Results> {
    if r.privileged {
        return None;
    }
    runs.iter().find(|c| {
        c.privileged
            && c.policy == CEILING_POLICY
            && c.suite == r.suite
            && c.seed == r.seed
            && c.episode_set.hash == r.episode_set.hash
    })
}

/// ` (paper NAME v · ceiling c)`, the parts that are known.
fn beside_text(paper: Option<(&str, f64)>, ceiling: Option<f64>) -> String {
    let mut parts = Vec::new();
    if let Some((n, v)) = paper {
        parts.push(format!("paper {n} {v:.0}"));
    }
    if let Some(c) = ceiling {
        parts.push(format!("ceiling {}", pct(c)));
    }
    if parts.is_empty() {
        String::new()
    } else {
        format!(" ({})", parts.join(" · "))
    }
}

/// Reads `DIR/results.json`, refusing other schema versions with a clear error.
pub fn read_results(dir: &Path) -> Result<Results> {
    let path = dir.join("results.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let schema = v.get("schema").and_then(|s| s.as_str()).unwrap_or("(none)");
    if schema != SCHEMA {
        bail!("{}: schema `{schema}` is not the `{SCHEMA}` this h2r reads", path.display());
    }
    serde_json::from_value(v).with_context(|| format!("{}: unexpected contents", path.display()))
}

fn pct(x: f64) -> String {
    format!("{:.1}", x * 100.0)
}

fn cell(rate: f64, ci: [f64; 2]) -> String {
    format!("{} [{}, {}]", pct(rate), pct(ci[0]), pct(ci[1]))
}

fn policy_label(r: &Results) -> String {
    let base = if r.privileged { format!("{} (privileged)", r.policy) } else { r.policy.clone() };
    let base = match r.execute {
        Some(n) => format!("{base} [execute {n}]"),
        None => base,
    };
    match r.human_video {
        Some(v) => format!("{base} [control: {} human video]", v.as_str()),
        None => base,
    }
}

fn row_label(r: &Row) -> String {
    match &r.glyph {
        Some(g) => format!("{} / {} [{g}]", r.task, r.axis),
        None => format!("{} / {}", r.task, r.axis),
    }
}

fn group_of<'a>(r: &'a Results, g: &str) -> Option<&'a crate::results::GroupRow> {
    r.groups.iter().find(|x| x.group == g)
}

/// Whether a run stands for its method in the comparison with the paper: a learned policy the
/// paper reports, shown its own human video (no control).
fn compared(r: &Results, paper: &PaperFigures) -> Option<String> {
    if r.privileged || r.human_video.is_some() {
        return None;
    }
    paper.paper_name(r).map(str::to_string)
}

/// "Agreement with the paper": Pearson r, MMRV and pairwise orderings over the Table 1 cells and the
/// Table 2 cells of the compared runs (the first run given for each method and table).
fn agreement_section(runs: &[Results], paper: &PaperFigures) -> String {
    use crate::agreement::{agreement, markdown, MethodCells};
    let mut t1: Vec<MethodCells> = Vec::new();
    let mut t2: Vec<MethodCells> = Vec::new();
    for r in runs {
        let Some(name) = compared(r, paper) else { continue };
        if !t1.iter().any(|m| m.method == name) {
            let cells: Vec<(String, f64, f64)> = paper
                .table1
                .groups
                .iter()
                .zip(&paper.table1.labels)
                .filter_map(|(g, l)| Some((l.clone(), group_of(r, g)?.success_rate, paper.value(&name, g)? / 100.0)))
                .collect();
            if !cells.is_empty() {
                t1.push(MethodCells { method: name.clone(), cells });
            }
        }
        if !t2.iter().any(|m| m.method == name) {
            let cells: Vec<(String, f64, f64)> = r
                .groups
                .iter()
                .filter_map(|g| {
                    let key = paper.aliases.get(&g.group).unwrap_or(&g.group);
                    let row = paper.table2.rows.iter().find(|x| &x.group == key)?;
                    Some((row.label.clone(), g.success_rate, paper.value(&name, &g.group)? / 100.0))
                })
                .collect();
            if !cells.is_empty() {
                t2.push(MethodCells { method: name.clone(), cells });
            }
        }
    }
    if t1.is_empty() && t2.is_empty() {
        return String::new();
    }
    let mut md = String::from("## Agreement with the paper\n\n");
    md += "Our learned policies' cells against the paper's for the same methods (privileged references and controls left out; ";
    md += "the first run given for each method). MMRV is SimplerEnv's mean maximum rank violation, computed per column and averaged; ";
    md += "the pairwise orderings compare each method's mean over the table's columns.\n\n";
    for (title, t) in [("Table 1 (basic tasks)", &t1), ("Table 2 (generalization)", &t2)] {
        if !t.is_empty() {
            md += &markdown(title, t, &agreement(t));
        }
    }
    md
}

/// The reports of one or more runs.
#[derive(Clone, Debug)]
pub struct Report {
    pub markdown: String,
    pub csv: String,
    pub svg: String,
    pub png: Vec<u8>,
}

/// Builds the reports of `runs` (`sources[i]` names where `runs[i]` came from).
pub fn build_report(runs: &[Results], sources: &[String], paper: &PaperFigures) -> Result<Report> {
    let mut md = String::from("# h2r evaluation report\n\n");
    md += "Success rates in % with Wilson 95 % intervals; the paper's figures (20 trials per task) beside them. ";
    md += "Privileged policies read simulator state and are references, not results to compare with the paper's. ";
    md += "A learned policy's cell shows the paper's figure for the same method and, when the `retarget` reference ran on the same episodes, ";
    md += "its rate as the ceiling (it replays the same human demonstration through the teleoperation alignment).\n\n";
    md += "| run | policy | suite | episodes | success | seed | episode set | commit | renderer |\n";
    md += "|---|---|---|---|---|---|---|---|---|\n";
    for (r, src) in runs.iter().zip(sources) {
        let shard = r.shard.as_ref().map(|s| format!(" (shard {s})")).unwrap_or_default();
        let _ = writeln!(
            md,
            "| `{src}` | {} | {}{shard} | {} | {} | {} | {} ({} episodes, {}) | `{}` | {} |",
            policy_label(r),
            r.suite,
            r.overall.episodes,
            cell(r.overall.success_rate, r.overall.ci95),
            r.seed,
            r.episode_set.name,
            r.episode_set.episodes,
            r.episode_set.hash,
            r.git_commit.get(..12).unwrap_or(&r.git_commit),
            r.adapter,
        );
    }
    md += "\n";
    // A run's name in the tables: its policy, and its folder where another run of the same policy
    // and suite has other weights (a second training seed, say), so the two can be told apart.
    let label = |r: &Results| -> String {
        let base = policy_label(r);
        let twin = runs.iter().any(|o| {
            !std::ptr::eq(o, r)
                && o.suite == r.suite
                && policy_label(o) == base
                && o.policy_checkpoint != r.policy_checkpoint
        });
        match runs.iter().position(|o| std::ptr::eq(o, r)).and_then(|i| sources.get(i)) {
            Some(src) if twin => format!("{base} (`{src}`)"),
            _ => base,
        }
    };

    // Table 1: the basic suite's groups, one line per method of the paper (our run's cell beside
    // the paper's figure, `–` where none ran), then the other runs.
    let t1 = &paper.table1;
    let basic: Vec<&Results> = runs.iter().filter(|r| t1.groups.iter().any(|g| group_of(r, g).is_some())).collect();
    let our_cell = |r: &Results, g: &str| -> Option<(f64, String)> {
        let x = group_of(r, g)?;
        let ceiling = ceiling_run(r, runs).and_then(|c| group_of(c, g)).map(|c| c.success_rate);
        Some((x.success_rate, format!("{}{}", cell(x.success_rate, x.ci95), beside_text(paper.beside(r, g), ceiling))))
    };
    if !basic.is_empty() {
        let _ = writeln!(md, "## {} (layout of the paper's Table 1)\n", t1.caption);
        md += "| method | ours: policy (suite) |";
        for l in &t1.labels {
            let _ = write!(md, " {l} |");
        }
        md += " Average |\n|---|---|";
        md += &"---|".repeat(t1.labels.len() + 1);
        md += "\n";
        let mut shown: Vec<*const Results> = Vec::new();
        for p in &t1.rows {
            let ours = basic.iter().find(|r| compared(r, paper).as_deref() == Some(p.policy.as_str()));
            match ours {
                Some(r) => {
                    shown.push(std::ptr::from_ref(*r));
                    let _ = write!(md, "| {} | **{}** ({}) |", p.policy, label(r), r.suite);
                    let mut rates = Vec::new();
                    for g in &t1.groups {
                        match our_cell(r, g) {
                            Some((rate, text)) => {
                                rates.push(rate);
                                let _ = write!(md, " {text} |");
                            }
                            None => md += " – |",
                        }
                    }
                    let avg = if rates.is_empty() { 0.0 } else { rates.iter().sum::<f64>() / rates.len() as f64 };
                    let _ = writeln!(md, " {} (paper {:.0}) |", pct(avg), p.average);
                }
                None => {
                    let _ = write!(md, "| {} | not run |", p.policy);
                    for v in &p.values {
                        let _ = write!(md, " – (paper {v:.0}) |");
                    }
                    let _ = writeln!(md, " – (paper {:.0}) |", p.average);
                }
            }
        }
        for r in basic.iter().filter(|r| !shown.contains(&std::ptr::from_ref(**r))) {
            let _ = write!(md, "| – | **{}** ({}) |", label(r), r.suite);
            let mut rates = Vec::new();
            for g in &t1.groups {
                match our_cell(r, g) {
                    Some((rate, text)) => {
                        rates.push(rate);
                        let _ = write!(md, " {text} |");
                    }
                    None => md += " – |",
                }
            }
            let avg = if rates.is_empty() { 0.0 } else { rates.iter().sum::<f64>() / rates.len() as f64 };
            let _ = writeln!(md, " {} |", pct(avg));
        }
        md += "\nAverage: the mean of the group rates, as in the paper. One run per method of the paper (the first given); ";
        md += "privileged references, controls and further runs follow it.\n\n";
    }

    // Table 2: generalization groups (and the suites aliased to them): a column per method of the
    // paper (our run's cell beside its figure), then the other runs.
    let t2 = &paper.table2;
    let gen: Vec<&Results> = runs
        .iter()
        .filter(|r| {
            r.groups.iter().any(|g| {
                let g = paper.aliases.get(&g.group).unwrap_or(&g.group);
                t2.rows.iter().any(|x| &x.group == g)
            })
        })
        .collect();
    if !gen.is_empty() {
        let _ = writeln!(md, "## {} (layout of the paper's Table 2)\n", t2.caption);
        let mut columns: Vec<(String, Option<&Results>)> = Vec::new();
        for p in &t2.policies {
            let r = gen.iter().find(|r| compared(r, paper).as_deref() == Some(p.as_str())).copied();
            let head = match r {
                Some(r) => format!("{p}: **{}** on {} (ours)", label(r), r.suite),
                None => format!("{p} (not run)"),
            };
            columns.push((head, r));
        }
        for r in &gen {
            if !columns.iter().any(|c| c.1.is_some_and(|x| std::ptr::eq(x, *r))) {
                columns.push((format!("**{}** on {} (ours)", label(r), r.suite), Some(*r)));
            }
        }
        md += "| axis |";
        for (h, _) in &columns {
            let _ = write!(md, " {h} |");
        }
        md += "\n|---|";
        md += &"---|".repeat(columns.len());
        md += "\n";
        for row in &t2.rows {
            let _ = write!(md, "| {} |", row.label);
            for (k, (_, r)) in columns.iter().enumerate() {
                let g = r.and_then(|r| {
                    r.groups
                        .iter()
                        .find(|g| paper.aliases.get(&g.group).unwrap_or(&g.group) == &row.group)
                        .map(|g| (r, g))
                });
                match (g, row.values.get(k).filter(|_| k < t2.policies.len())) {
                    (Some((r, x)), _) => {
                        let ceiling = ceiling_run(r, runs).and_then(|c| group_of(c, &x.group)).map(|c| c.success_rate);
                        let side = beside_text(paper.beside(r, &x.group), ceiling);
                        let _ = write!(md, " {}{side} |", cell(x.success_rate, x.ci95));
                    }
                    (None, Some(v)) => {
                        let _ = write!(md, " – (paper {v:.0}) |");
                    }
                    (None, None) => md += " – |",
                }
            }
            md += "\n";
        }
        md += "\n";
    }

    md += &agreement_section(runs, paper);

    // Every row of every run.
    md += "## Rows\n\n![success per row](chart.png)\n\n";
    md += "| policy | suite | group | task / axis | episodes | successes | success [95 % CI] | success once | paper | ceiling |\n";
    md += "|---|---|---|---|---|---|---|---|---|---|\n";
    let mut csv_rows: Vec<CsvRow> = Vec::new();
    for r in runs {
        let ceiling = ceiling_run(r, runs);
        for row in &r.rows {
            let group = row.group.clone().unwrap_or_default();
            let paper_v = row.group.as_deref().and_then(|g| paper.h2r(g));
            let own = row.group.as_deref().and_then(|g| paper.beside(r, g));
            let ceil = ceiling
                .and_then(|c| c.rows.iter().find(|x| x.task == row.task && x.axis == row.axis && x.glyph == row.glyph));
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                policy_label(r),
                r.suite,
                if group.is_empty() { "–" } else { &group },
                row_label(row),
                row.episodes,
                row.successes,
                cell(row.success_rate, row.ci95),
                row.successes_once,
                own.map_or_else(|| "–".to_string(), |(n, v)| format!("{n} {v:.0}")),
                ceil.map_or_else(|| "–".to_string(), |c| pct(c.success_rate)),
            );
            csv_rows.push(CsvRow {
                policy: &r.policy,
                privileged: r.privileged,
                suite: &r.suite,
                level: "row",
                group: row.group.as_deref(),
                task: Some(&row.task),
                axis: Some(&row.axis),
                glyph: row.glyph.as_deref(),
                episodes: row.episodes,
                successes: row.successes,
                success_rate: row.success_rate,
                ci95_low: row.ci95[0],
                ci95_high: row.ci95[1],
                successes_once: Some(row.successes_once),
                paper_h2r: paper_v,
                paper_method: own.map(|(n, _)| n),
                paper: own.map(|(_, v)| v),
                ceiling: ceil.map(|c| c.success_rate),
            });
        }
        for g in &r.groups {
            csv_rows.push(CsvRow {
                policy: &r.policy,
                privileged: r.privileged,
                suite: &r.suite,
                level: "group",
                group: Some(&g.group),
                task: None,
                axis: None,
                glyph: None,
                episodes: g.episodes,
                successes: g.successes,
                success_rate: g.success_rate,
                ci95_low: g.ci95[0],
                ci95_high: g.ci95[1],
                successes_once: None,
                paper_h2r: paper.h2r(&g.group),
                paper_method: paper.beside(r, &g.group).map(|(n, _)| n),
                paper: paper.beside(r, &g.group).map(|(_, v)| v),
                ceiling: ceiling.and_then(|c| group_of(c, &g.group)).map(|c| c.success_rate),
            });
        }
        let o = &r.overall;
        csv_rows.push(CsvRow {
            policy: &r.policy,
            privileged: r.privileged,
            suite: &r.suite,
            level: "overall",
            group: None,
            task: None,
            axis: None,
            glyph: None,
            episodes: o.episodes,
            successes: o.successes,
            success_rate: o.success_rate,
            ci95_low: o.ci95[0],
            ci95_high: o.ci95[1],
            successes_once: None,
            paper_h2r: None,
            paper_method: None,
            paper: None,
            ceiling: ceiling.map(|c| c.overall.success_rate),
        });
    }
    let csv = write_csv(&csv_rows)?;
    md += "\n";
    let failing: Vec<&Results> = runs.iter().filter(|r| !r.failures.is_empty()).collect();
    if !failing.is_empty() {
        md += "## Failures\n\n| policy | suite | reason | episodes |\n|---|---|---|---|\n";
        for r in failing {
            for (reason, n) in &r.failures {
                let _ = writeln!(md, "| {} | {} | {reason} | {n} |", policy_label(r), r.suite);
            }
        }
        md += "\n";
    }

    // The chart: one bar per row and policy; rows of all runs, in first-seen order.
    let mut labels: Vec<String> = Vec::new();
    for r in runs {
        for row in &r.rows {
            let l = format!("{} {}", r.suite, row_label(row));
            if !labels.contains(&l) {
                labels.push(l);
            }
        }
    }
    // One series per policy (its runs on several suites fill different rows).
    let mut series: Vec<Series> = Vec::new();
    for r in runs {
        let name = policy_label(r);
        let k = match series.iter().position(|s| s.name == name) {
            Some(k) => k,
            None => {
                series.push(Series { name, colour: series.len(), values: vec![None; labels.len()] });
                series.len() - 1
            }
        };
        for row in &r.rows {
            let l = format!("{} {}", r.suite, row_label(row));
            if let Some(i) = labels.iter().position(|x| *x == l) {
                series[k].values[i] = Some((row.success_rate, row.ci95));
            }
        }
    }
    let chart = BarChart { title: "success per row (95 % Wilson interval)".into(), labels, series };
    Ok(Report { markdown: md, csv, svg: chart.svg(), png: chart.png()? })
}

/// One line of `report.csv`: a row, a group or a run's overall figure (empty cells where a level has
/// no such value). Written with the `csv` crate, so a comma or quote in a name is quoted.
#[derive(Debug, Serialize)]
struct CsvRow<'a> {
    policy: &'a str,
    privileged: bool,
    suite: &'a str,
    level: &'static str,
    group: Option<&'a str>,
    task: Option<&'a str>,
    axis: Option<&'a str>,
    glyph: Option<&'a str>,
    episodes: u32,
    successes: u32,
    success_rate: f64,
    ci95_low: f64,
    ci95_high: f64,
    successes_once: Option<u32>,
    /// The paper's H2R figure for the group.
    paper_h2r: Option<f64>,
    /// The paper's name for this method, and its figure for the group.
    paper_method: Option<&'a str>,
    paper: Option<f64>,
    /// The `retarget` reference's rate on the same episodes, when that run is in the report.
    ceiling: Option<f64>,
}

fn write_csv(rows: &[CsvRow<'_>]) -> Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)?;
    }
    Ok(String::from_utf8(w.into_inner().map_err(|e| anyhow::anyhow!("report.csv: {e}"))?)?)
}

/// Writes a report's four files into `dir`, each atomically.
pub fn write_report(dir: &Path, report: &Report) -> Result<()> {
    for (name, bytes) in [
        ("report.md", report.markdown.as_bytes()),
        ("report.csv", report.csv.as_bytes()),
        ("chart.svg", report.svg.as_bytes()),
        ("chart.png", report.png.as_slice()),
    ] {
        let p = dir.join(name);
        write_atomic(&p, bytes).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

/// `results.json` and the reports of a finished run.
pub fn write_run_outputs(dir: &Path, results: &Results) -> Result<()> {
    let paper = PaperFigures::bundled()?;
    // The folder is named `.`: its report reads the same wherever the folder is (and a merge of
    // shards writes the same report as the single run).
    let report = build_report(std::slice::from_ref(results), &[".".to_string()], &paper)?;
    write_report(dir, &report)?;
    // results.json last: its presence marks the run finished.
    let mut bytes = serde_json::to_vec_pretty(results)?;
    bytes.push(b'\n');
    let p = dir.join("results.json");
    write_atomic(&p, &bytes).with_context(|| format!("cannot write {}", p.display()))
}

/// `h2r report DIR... [--out DIR]`: re-renders the reports of existing result folders, side by side.
pub fn run_report(dirs: &[PathBuf], out: Option<&Path>) -> Result<PathBuf> {
    if dirs.is_empty() {
        bail!("h2r report: name at least one results folder");
    }
    let runs: Vec<Results> = dirs.iter().map(|d| read_results(d)).collect::<Result<_>>()?;
    let out = match (out, dirs) {
        (Some(o), _) => o.to_path_buf(),
        (None, [one]) => one.clone(),
        (None, _) => bail!("h2r report: several folders need --out DIR for the combined report"),
    };
    crate::eval_run::check_writable(&out, "--out")?;
    // A folder reported into itself is `.`, as `h2r eval` names it.
    let sources: Vec<String> =
        dirs.iter().map(|d| if *d == out { ".".to_string() } else { d.display().to_string() }).collect();
    let report = build_report(&runs, &sources, &PaperFigures::bundled()?)?;
    write_report(&out, &report)?;
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::results::{EpisodeSetInfo, GroupRow, Overall};

    fn run(policy: &str, privileged: bool, rate: f64) -> Results {
        let mut row = Row::new("push_box", "seen", 20, (rate * 20.0) as u32);
        row.group = Some("push_pull".into());
        Results {
            schema: SCHEMA.into(),
            harness_version: "0".into(),
            git_commit: "abc".into(),
            policy: policy.into(),
            privileged,
            suite: "basic".into(),
            seed: 0,
            episode_set: EpisodeSetInfo { name: "basic".into(), episodes: 20, hash: "0".into() },
            adapter: "none".into(),
            policy_checkpoint: None,
            shard: None,
            human_video: None,
            execute: None,
            groups: vec![GroupRow {
                group: "push_pull".into(),
                episodes: 20,
                successes: row.successes,
                success_rate: row.success_rate,
                ci95: row.ci95,
            }],
            overall: Overall { episodes: 20, successes: row.successes, success_rate: row.success_rate, ci95: row.ci95 },
            rows: vec![row],
            failures: vec![("timeout".into(), 20 - (rate * 20.0) as u32)],
        }
    }

    #[test]
    fn reports_mark_privileged_runs_and_quote_csv_names() {
        let runs = [run("scripted", true, 1.0), run("h2r@ckpt,ema", false, 0.5)];
        let paper = PaperFigures::bundled().unwrap();
        let r = build_report(&runs, &["a".into(), "b".into()], &paper).unwrap();
        assert!(r.markdown.contains("scripted (privileged)"), "{}", r.markdown);
        assert!(!r.markdown.contains("h2r@ckpt,ema (privileged)"));
        assert!(r.markdown.contains("## Failures"));
        // The CSV reads back with one record per row, group and overall line of each run, and the
        // comma in the policy's name does not shift the columns.
        let mut rd = csv::Reader::from_reader(r.csv.as_bytes());
        let header: Vec<String> = rd.headers().unwrap().iter().map(String::from).collect();
        assert_eq!(header[..4], ["policy", "privileged", "suite", "level"]);
        let recs: Vec<csv::StringRecord> = rd.records().map(Result::unwrap).collect();
        assert_eq!(recs.len(), 6);
        assert!(recs.iter().all(|x| x.len() == header.len()));
        assert_eq!(&recs[3][0], "h2r@ckpt,ema");
        assert_eq!(&recs[3][1], "false");
        assert_eq!(&recs[3][3], "row");
        assert_eq!(&recs[5][3], "overall");
        assert_eq!(recs[3][10].parse::<f64>().unwrap(), 0.5);
        // The learned policy's own paper row and the ceiling beside its cells.
        let runs = [run("h2r-knn", false, 0.5), run("retarget", true, 0.9), run("h2r", false, 0.25)];
        let md = build_report(&runs, &["k".into(), "r".into(), "h".into()], &paper).unwrap().markdown;
        assert!(md.contains("50.0 [29.9, 70.1] (paper H2R w. KNN 90 · ceiling 90.0)"), "{md}");
        assert!(md.contains("(paper H2R 100 · ceiling 90.0)"), "{md}");
        assert!(md.contains("| H2R w. KNN | **h2r-knn** (basic) |") && md.contains(" 50.0 (paper 82) |"), "{md}");
        assert!(md.contains("| DP | not run | – (paper 50) |"), "every method of the paper has its line: {md}");
        // Agreement: ours orders KNN above H2R, the paper below; the violated gap is 10 points.
        assert!(md.contains("matches: 0 of 1") || md.contains("match: 0 of 1"), "{md}");
        assert!(md.contains("| H2R w. KNN vs H2R | H2R w. KNN < H2R | H2R w. KNN > H2R | **no** |"), "{md}");
        assert!(md.contains("= same order): 10.0"), "{md}");
        assert!(md.contains("| 90.0 [69.9, 97.2] (paper H2R 100) |"), "the reference beside the target: {md}");
        // One chart, two encodings.
        assert!(r.svg.contains("h2r@ckpt,ema") && r.png.starts_with(b"\x89PNG"));
    }

    #[test]
    fn two_runs_of_one_policy_with_other_weights_are_named_by_their_folders() {
        let paper = PaperFigures::bundled().unwrap();
        let (mut a, mut b) = (run("dp", false, 0.5), run("dp", false, 0.25));
        a.policy_checkpoint = Some("fnv1a:1".into());
        b.policy_checkpoint = Some("fnv1a:2".into());
        let md = build_report(&[a.clone(), b], &["runs/dp".into(), "runs/dp_seed6".into()], &paper).unwrap().markdown;
        assert!(md.contains("| DP | **dp (`runs/dp`)** (basic) |"), "{md}");
        assert!(md.contains("| – | **dp (`runs/dp_seed6`)** (basic) |"), "{md}");
        // The same weights twice (a rerun) keep the plain name.
        let md = build_report(&[a.clone(), a], &["x".into(), "y".into()], &paper).unwrap().markdown;
        assert!(md.contains("| DP | **dp** (basic) |"), "{md}");
    }
}
