//! The physics world: the robot as a rapier multibody, the table and objects, stepping.

mod arm;
pub mod groups;
mod objects;
mod shapes;
mod world;

pub use arm::{Arm, ArmConfig, ArmError};
pub use objects::{insert_object, insert_room, insert_table, ObjectSpec, Shape, SimObject, TableSpec};
pub use shapes::collider_for;
pub use world::{FrameCommand, SimConfig, SimWorld, TOUCH_IMPULSE};
