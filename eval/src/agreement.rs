//! How well our success rates agree with the paper's: Pearson's r over the cells of a table, the
//! mean maximum rank violation (MMRV, SimplerEnv's measure of how far the methods' order differs),
//! and, for every pair of methods, whether the two tables order them the same way.

use std::fmt::Write as _;

/// One method's cells of a table: `(column, ours, paper)`, rates in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct MethodCells {
    /// The paper's name of the method.
    pub method: String,
    pub cells: Vec<(String, f64, f64)>,
}

impl MethodCells {
    /// The mean of our cells and of the paper's.
    #[must_use]
    pub fn means(&self) -> (f64, f64) {
        let n = self.cells.len().max(1) as f64;
        (self.cells.iter().map(|c| c.1).sum::<f64>() / n, self.cells.iter().map(|c| c.2).sum::<f64>() / n)
    }
}

/// Pearson's correlation of `xs` and `ys`; `None` with fewer than 3 pairs or no spread on a side.
#[must_use]
pub fn pearson(xs: &[f64], ys: &[f64]) -> Option<f64> {
    let n = xs.len();
    if n < 3 || ys.len() != n {
        return None;
    }
    let mx = xs.iter().sum::<f64>() / n as f64;
    let my = ys.iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in xs.iter().zip(ys) {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx) * (x - mx);
        syy += (y - my) * (y - my);
    }
    if sxx <= 0.0 || syy <= 0.0 {
        return None;
    }
    Some(sxy / (sxx * syy).sqrt())
}

/// Maximum rank violation of one column (SimplerEnv, Li et al. 2024): for each method `i`, the
/// largest paper gap `|paper_i − paper_j|` over the methods `j` whose order in ours differs from
/// the paper's (`ours_i < ours_j` ≠ `paper_i < paper_j`), averaged over the methods. 0 when the
/// orders agree; `None` with fewer than two methods.
#[must_use]
pub fn mmrv(ours: &[f64], paper: &[f64]) -> Option<f64> {
    let n = ours.len();
    if n < 2 || paper.len() != n {
        return None;
    }
    let mut total = 0.0;
    for i in 0..n {
        let mut worst: f64 = 0.0;
        for j in 0..n {
            if (ours[i] < ours[j]) != (paper[i] < paper[j]) {
                worst = worst.max((paper[i] - paper[j]).abs());
            }
        }
        total += worst;
    }
    Some(total / n as f64)
}

/// A table's agreement figures.
#[derive(Clone, Debug, PartialEq)]
pub struct Agreement {
    pub cells: usize,
    pub pearson: Option<f64>,
    /// MMRV averaged over the columns every method has.
    pub mmrv: Option<f64>,
    /// For each pair (a, b): the sign of a − b in the paper's means and in ours (−1, 0, 1).
    pub pairs: Vec<(String, String, i8, i8)>,
}

fn sign(x: f64) -> i8 {
    if x.abs() < 1e-9 {
        0
    } else if x > 0.0 {
        1
    } else {
        -1
    }
}

/// The agreement of `methods`' cells with the paper's.
#[must_use]
pub fn agreement(methods: &[MethodCells]) -> Agreement {
    let (xs, ys): (Vec<f64>, Vec<f64>) = methods.iter().flat_map(|m| m.cells.iter().map(|c| (c.1, c.2))).unzip();
    let mut columns: Vec<&str> = Vec::new();
    for m in methods {
        for c in &m.cells {
            if !columns.contains(&c.0.as_str()) {
                columns.push(&c.0);
            }
        }
    }
    let per_column: Vec<f64> = columns
        .iter()
        .filter_map(|col| {
            let got: Vec<(f64, f64)> =
                methods.iter().filter_map(|m| m.cells.iter().find(|c| c.0 == *col).map(|c| (c.1, c.2))).collect();
            if got.len() != methods.len() {
                return None;
            }
            let (o, p): (Vec<f64>, Vec<f64>) = got.into_iter().unzip();
            mmrv(&o, &p)
        })
        .collect();
    let mmrv = (!per_column.is_empty()).then(|| per_column.iter().sum::<f64>() / per_column.len() as f64);
    let mut pairs = Vec::new();
    for (i, a) in methods.iter().enumerate() {
        for b in &methods[i + 1..] {
            let ((oa, pa), (ob, pb)) = (a.means(), b.means());
            pairs.push((a.method.clone(), b.method.clone(), sign(pa - pb), sign(oa - ob)));
        }
    }
    Agreement { cells: xs.len(), pearson: pearson(&xs, &ys), mmrv, pairs }
}

fn order(a: &str, b: &str, s: i8) -> String {
    match s {
        1 => format!("{a} > {b}"),
        -1 => format!("{a} < {b}"),
        _ => format!("{a} = {b}"),
    }
}

/// The agreement of one table as markdown lines.
#[must_use]
pub fn markdown(title: &str, methods: &[MethodCells], a: &Agreement) -> String {
    let mut md = format!("### {title}\n\n");
    let names: Vec<&str> = methods.iter().map(|m| m.method.as_str()).collect();
    let _ = writeln!(md, "Methods: {} ({} cells).\n", names.join(", "), a.cells);
    let _ = writeln!(
        md,
        "- Pearson r over the cells: {}",
        a.pearson.map_or_else(|| "– (fewer than 3 cells, or no spread)".to_string(), |r| format!("{r:.3}"))
    );
    let _ = writeln!(
        md,
        "- MMRV (mean maximum rank violation, in points of the paper's rates; 0 = same order): {}",
        a.mmrv.map_or_else(|| "– (needs two methods)".to_string(), |m| format!("{:.1}", m * 100.0))
    );
    if !a.pairs.is_empty() {
        let agree = a.pairs.iter().filter(|p| p.2 == p.3).count();
        let _ = writeln!(md, "- Pairwise orderings of the methods' means that match: {agree} of {}\n", a.pairs.len());
        md += "| pair | paper | ours | match |\n|---|---|---|---|\n";
        for (x, y, p, o) in &a.pairs {
            let _ = writeln!(
                md,
                "| {x} vs {y} | {} | {} | {} |",
                order(x, y, *p),
                order(x, y, *o),
                if p == o { "yes" } else { "**no**" }
            );
        }
    }
    md += "\n";
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pearson_of_known_series() {
        let r = pearson(&[1.0, 2.0, 3.0, 4.0], &[2.0, 4.0, 6.0, 8.0]).unwrap_or(0.0);
        assert!((r - 1.0).abs() < 1e-12);
        let r = pearson(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap_or(0.0);
        assert!((r + 1.0).abs() < 1e-12);
        // x = 1..5, y = (2, 1, 4, 3, 5): r = 0.8.
        let r = pearson(&[1.0, 2.0, 3.0, 4.0, 5.0], &[2.0, 1.0, 4.0, 3.0, 5.0]).unwrap_or(0.0);
        assert!((r - 0.8).abs() < 1e-12, "{r}");
        assert_eq!(pearson(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        assert_eq!(pearson(&[1.0, 2.0], &[1.0, 2.0]), None);
    }

    #[test]
    fn mmrv_counts_the_largest_violated_gap() {
        // Same order: no violation.
        assert_eq!(mmrv(&[0.1, 0.5, 0.9], &[0.2, 0.6, 0.8]), Some(0.0));
        // Ours swaps the first two: each of them has the paper gap 0.4 violated, the third none.
        let m = mmrv(&[0.5, 0.1, 0.9], &[0.2, 0.6, 0.8]).unwrap_or(0.0);
        assert!((m - 0.8 / 3.0).abs() < 1e-12, "{m}");
        assert_eq!(mmrv(&[0.5], &[0.2]), None);
    }

    #[test]
    fn pairs_compare_means() {
        let m = |name: &str, o: f64, p: f64| MethodCells {
            method: name.into(),
            cells: vec![("a".into(), o, p), ("b".into(), o, p)],
        };
        let a = agreement(&[m("X", 0.2, 0.9), m("Y", 0.5, 0.3), m("Z", 0.1, 0.1)]);
        assert_eq!(a.cells, 6);
        assert_eq!(a.pairs[0], ("X".into(), "Y".into(), 1, -1));
        assert_eq!(a.pairs[1], ("X".into(), "Z".into(), 1, 1));
        let md = markdown("Table 1", &[m("X", 0.2, 0.9)], &agreement(&[m("X", 0.2, 0.9)]));
        assert!(md.contains("needs two methods"), "{md}");
    }
}
