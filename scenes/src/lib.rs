//! h2r-scenes: tasks as data, episode specs sampled from seeds, success predicates, generalisation
//! axes, glyphs and suites.
//!
//! A task (`assets/tasks/<name>.toml`) names its objects, their placement regions, a time limit, a
//! language instruction, its goal as predicates and its demonstration script. An [`EpisodeSpec`]
//! holds every sampled value of one episode (placements and the axis's changes), so replaying it
//! reproduces the episode. A suite (`assets/suites/<name>.toml`) lists task rows with their axis and
//! has a fixed episode set committed in `assets/episodes/<name>.jsonl`.

#![forbid(unsafe_code)]

pub mod demo;
pub mod episode;
pub mod glyph;
pub mod instructions;
pub mod library;
pub mod monitor;
pub mod predicate;
pub mod skills;
pub mod suite;
pub mod task;
pub mod variant;

pub use episode::{Axis, EpisodeFacts, EpisodeSpec, ObjectPlacement, ALL_AXES};
pub use glyph::{glyphs_file, GlyphSet};
pub use library::{objects_file, LibraryObject, ObjectLibrary};
pub use monitor::{GoalMonitor, PredicateValue};
pub use predicate::Predicate;
pub use suite::{episode_set_file, load_suite, suite_names, suites_dir, Suite, SuiteEpisode, SuiteError, SuiteRow};
pub use task::{
    load_task, task_names, tasks_dir, GlyphTimeLimit, Region, Step, TaskError, TaskId, TaskObject, TaskSpec,
};
pub use variant::{sample_episode, Variants};
