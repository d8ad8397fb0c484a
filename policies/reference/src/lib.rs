//! h2r-policy-reference: the privileged reference policies. `scripted` performs each task's
//! demonstration script on the simulator's state: it shows that every episode is solvable. `retarget`
//! replays the episode's human demonstration through the paper's teleop retargeting, open loop: the
//! upper bound a perfect human-video policy could reach. Both plan with `h2r_scenes::skills`.

#![forbid(unsafe_code)]

pub mod retarget;
pub mod scripted;

pub use retarget::RetargetPolicy;
pub use scripted::ScriptedPolicy;
