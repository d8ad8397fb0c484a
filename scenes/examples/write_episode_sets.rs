//! Writes the fixed episode set of every bundled suite to `assets/episodes/<suite>.jsonl` (seed 0,
//! the suite's episode count and glyphs): `cargo run --release -p h2r-scenes --example
//! write_episode_sets`. The test `committed_episode_sets_match_sampling` checks the files stay true.

use std::io::Write;

use h2r_scenes::suite::episode_set_file;
use h2r_scenes::{load_suite, suite_names, suites_dir, tasks_dir, Variants};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let variants = Variants::bundled()?;
    for name in suite_names(&suites_dir()) {
        let suite = load_suite(&suites_dir(), &name, &tasks_dir())?;
        let tasks = suite.tasks(&tasks_dir())?;
        let eps = suite.sample(&tasks, &variants, suite.episodes, 0, &suite.glyphs)?;
        let path = episode_set_file(&name);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path)?);
        for e in &eps {
            serde_json::to_writer(&mut f, &e.spec)?;
            f.write_all(b"\n")?;
        }
        println!("{}: {} episodes", path.display(), eps.len());
    }
    Ok(())
}
