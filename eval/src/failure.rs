//! Why an episode failed: one enum, written to `episodes.jsonl` as the strings the harness has
//! always written (`setup: …`, `policy_error: …`, `physics_unstable: …`, `timeout`, …), so results
//! files keep their bytes, and read back from them.

use std::fmt;
use std::str::FromStr;

/// The reason an episode failed. Serialised as `category` or `category: message`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Failure {
    /// The world, its look or its glyph could not be built (`setup: …`).
    Setup(String),
    /// The policy failed, returned nothing or a non-finite action, or lacks an input it reads
    /// (`policy_error: …`).
    Policy(String),
    /// A body went non-finite or exploded (`physics_unstable: …`).
    PhysicsUnstable,
    /// Rendering a frame failed (`render: …`).
    Render(String),
    /// Writing the episode's PNG frames failed (`frames: …`).
    Frames(String),
    /// Writing the episode's MP4 failed (`video: …`).
    Video(String),
    /// The episode panicked (`panic: …`).
    Panic(String),
    /// The time limit passed with the goal not met (`timeout`).
    Timeout,
    /// The policy ended the episode with the goal not met (`goal_not_met`).
    GoalNotMet,
}

const PHYSICS_MESSAGE: &str = "a body went non-finite or exploded";

impl Failure {
    /// The category: the part before `: `, which `results.json` counts by.
    #[must_use]
    pub fn category(&self) -> &'static str {
        match self {
            Self::Setup(_) => "setup",
            Self::Policy(_) => "policy_error",
            Self::PhysicsUnstable => "physics_unstable",
            Self::Render(_) => "render",
            Self::Frames(_) => "frames",
            Self::Video(_) => "video",
            Self::Panic(_) => "panic",
            Self::Timeout => "timeout",
            Self::GoalNotMet => "goal_not_met",
        }
    }

    /// The message after the category, if any.
    #[must_use]
    pub fn message(&self) -> Option<&str> {
        match self {
            Self::Setup(m) | Self::Policy(m) | Self::Render(m) | Self::Frames(m) | Self::Video(m) | Self::Panic(m) => {
                Some(m)
            }
            Self::PhysicsUnstable => Some(PHYSICS_MESSAGE),
            Self::Timeout | Self::GoalNotMet => None,
        }
    }
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.message() {
            Some(m) => write!(f, "{}: {m}", self.category()),
            None => f.write_str(self.category()),
        }
    }
}

impl std::error::Error for Failure {}

impl From<h2r_scenes::demo::DemoError> for Failure {
    fn from(e: h2r_scenes::demo::DemoError) -> Self {
        Self::Setup(format!("human demonstration: {e}"))
    }
}

impl FromStr for Failure {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (cat, msg) = match s.split_once(": ") {
            Some((c, m)) => (c, Some(m.to_string())),
            None => (s, None),
        };
        let with =
            |make: fn(String) -> Failure| msg.clone().map(make).ok_or_else(|| format!("failure `{s}`: no message"));
        match cat {
            "setup" => with(Self::Setup),
            "policy_error" => with(Self::Policy),
            "render" => with(Self::Render),
            "frames" => with(Self::Frames),
            "video" => with(Self::Video),
            "panic" => with(Self::Panic),
            "physics_unstable" => Ok(Self::PhysicsUnstable),
            "timeout" if msg.is_none() => Ok(Self::Timeout),
            "goal_not_met" if msg.is_none() => Ok(Self::GoalNotMet),
            _ => Err(format!(
                "unknown failure `{s}`: expected setup, policy_error, physics_unstable, render, frames, video, panic, \
                 timeout or goal_not_met"
            )),
        }
    }
}

impl serde::Serialize for Failure {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Failure {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn failures_serialise_to_the_strings_results_files_hold() {
        let cases = [
            (Failure::Setup("no glyph `x` in strokes.toml".into()), "setup: no glyph `x` in strokes.toml"),
            (Failure::Policy("non-finite action".into()), "policy_error: non-finite action"),
            (Failure::PhysicsUnstable, "physics_unstable: a body went non-finite or exploded"),
            (Failure::Render("device lost".into()), "render: device lost"),
            (Failure::Frames("disk full".into()), "frames: disk full"),
            (Failure::Video("disk full".into()), "video: disk full"),
            (Failure::Panic("index out of bounds: a: b".into()), "panic: index out of bounds: a: b"),
            (Failure::Timeout, "timeout"),
            (Failure::GoalNotMet, "goal_not_met"),
        ];
        for (f, s) in cases {
            assert_eq!(f.to_string(), s);
            assert_eq!(serde_json::to_string(&f).unwrap(), serde_json::to_string(s).unwrap());
            assert_eq!(serde_json::from_str::<Failure>(&serde_json::to_string(s).unwrap()).unwrap(), f);
            assert_eq!(s.split(':').next().unwrap(), f.category());
        }
    }

    #[test]
    fn unknown_or_malformed_failures_are_refused() {
        for s in ["melted", "timeout: late", "setup", "policy_error"] {
            assert!(s.parse::<Failure>().is_err(), "{s}");
        }
    }
}
