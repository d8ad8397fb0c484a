//! Collision groups. The arm's links touch only objects (its collision shapes are coarse and would
//! otherwise scrape the table); the fingers touch objects and the table; objects touch everything;
//! the room (floor and walls) touches objects only.

use rapier3d::prelude::{Group, InteractionGroups, InteractionTestMode};

pub const ARM: Group = Group::GROUP_1;
pub const FINGER: Group = Group::GROUP_2;
pub const OBJECT: Group = Group::GROUP_3;
pub const TABLE: Group = Group::GROUP_4;

#[must_use]
pub fn arm() -> InteractionGroups {
    InteractionGroups::new(ARM, OBJECT, InteractionTestMode::And)
}
#[must_use]
pub fn finger() -> InteractionGroups {
    InteractionGroups::new(FINGER, OBJECT.union(TABLE), InteractionTestMode::And)
}
#[must_use]
pub fn object() -> InteractionGroups {
    InteractionGroups::new(OBJECT, ARM.union(FINGER).union(OBJECT).union(TABLE), InteractionTestMode::And)
}
#[must_use]
pub fn table() -> InteractionGroups {
    InteractionGroups::new(TABLE, FINGER.union(OBJECT), InteractionTestMode::And)
}
/// The room's floor and walls: objects only (the arm and fingers cannot reach them).
#[must_use]
pub fn room() -> InteractionGroups {
    InteractionGroups::new(TABLE, OBJECT, InteractionTestMode::And)
}
