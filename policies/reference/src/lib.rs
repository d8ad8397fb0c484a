//! h2r-policy-reference: the privileged reference policies. `scripted` performs each task's
//! demonstration script on the simulator's state: it shows that every episode is solvable. `retarget`
//! replays the episode's human demonstration through the paper's teleop retargeting, open loop: the
//! upper bound a perfect human-video policy could reach. Both plan with `h2r_scenes::skills`.

#![forbid(unsafe_code)]

use h2r_policy::{PolicyError, PrivilegedEpisode};
use h2r_scenes::EpisodeFacts;

pub mod retarget;
pub mod scripted;

pub use retarget::RetargetPolicy;
pub use scripted::ScriptedPolicy;

/// The episode's facts a privileged policy was handed at reset, or `MissingInput` for `policy`.
fn episode_facts<'a>(
    policy: &str,
    privileged: Option<&PrivilegedEpisode<'a>>,
) -> Result<&'a EpisodeFacts, PolicyError> {
    privileged
        .and_then(PrivilegedEpisode::get::<EpisodeFacts>)
        .ok_or_else(|| PolicyError::MissingInput { policy: policy.into(), input: "privileged_state" })
}
