//! h2r-scenes: tasks as data, episode specs sampled from seeds, and success predicates.
//!
//! A task (`assets/tasks/<name>.toml`) names its objects, their placement regions, a time limit, a
//! language instruction and its goal as predicates. An [`EpisodeSpec`] holds every sampled value of
//! one episode, so replaying it reproduces the episode.

pub mod episode;
pub mod predicate;
pub mod task;

pub use episode::{Axis, EpisodeSpec, ObjectPlacement};
pub use predicate::Predicate;
pub use task::{load_task, task_names, tasks_dir, Region, TaskError, TaskId, TaskObject, TaskSpec};
