//! Success predicates as small named types, evaluated on the simulated world.

use h2r_sim::physics::{Shape, SimWorld};
use serde::{Deserialize, Serialize};

/// A goal condition. In task files: `{ on = { object = "cube", support = "plate" } }`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Predicate {
    /// `object` rests on top of `support`: its centre lies over the support's top face (with a margin
    /// of 1 cm from the edge), its bottom is within 1.5 cm of that face, and it is nearly still.
    On { object: String, support: String },
}

/// Edge margin for `On`, metres.
const ON_EDGE_MARGIN: f64 = 0.01;
/// Height tolerance between the object's bottom and the support's top, metres.
const ON_HEIGHT_TOL: f64 = 0.015;
/// Largest speed of a resting object, m/s.
const ON_MAX_SPEED: f64 = 0.1;

impl Predicate {
    /// A short stable name for reports, e.g. `on(cube, plate)`.
    #[must_use]
    pub fn label(&self) -> String {
        match self {
            Predicate::On { object, support } => format!("on({object}, {support})"),
        }
    }

    /// Objects the predicate refers to.
    #[must_use]
    pub fn objects(&self) -> Vec<&str> {
        match self {
            Predicate::On { object, support } => vec![object, support],
        }
    }

    /// Whether the predicate holds now. Unknown objects make it false.
    #[must_use]
    pub fn holds(&self, world: &SimWorld) -> bool {
        match self {
            Predicate::On { object, support } => {
                let (Some(o), Some(s)) = (world.object(object), world.object(support)) else {
                    return false;
                };
                let op = o.pose(&world.physics);
                let sp = s.pose(&world.physics);
                on_top(&o.spec.shape, &op, &s.spec.shape, &sp) && o.speed(&world.physics) < ON_MAX_SPEED
            }
        }
    }
}

/// Geometric test behind `On`, for poses of the object and the support.
#[must_use]
pub fn on_top(obj: &Shape, obj_pose: &h2r_sim::math::Iso, sup: &Shape, sup_pose: &h2r_sim::math::Iso) -> bool {
    // Object centre in the support's frame.
    let local = sup_pose.inverse_transform_point(&obj_pose.translation.vector.into());
    let inside = match sup {
        Shape::Cylinder { radius, .. } => (local.x * local.x + local.y * local.y).sqrt() < radius - ON_EDGE_MARGIN,
        Shape::Box { size } => {
            local.x.abs() < size[0] / 2.0 - ON_EDGE_MARGIN && local.y.abs() < size[1] / 2.0 - ON_EDGE_MARGIN
        }
        Shape::Sphere { .. } => false,
    };
    let support_top = sup.half_height();
    let bottom = local.z - obj.half_height();
    inside && (bottom - support_top).abs() < ON_HEIGHT_TOL
}

#[cfg(test)]
mod tests {
    use super::*;
    use h2r_sim::math::Iso;

    const CUBE: Shape = Shape::Box { size: [0.04, 0.04, 0.04] };
    const PLATE: Shape = Shape::Cylinder { radius: 0.085, height: 0.012 };

    #[test]
    fn cube_resting_on_plate_is_on() {
        let plate = Iso::translation(0.45, 0.1, 0.006);
        assert!(on_top(&CUBE, &Iso::translation(0.46, 0.12, 0.012 + 0.02), &PLATE, &plate));
    }

    #[test]
    fn cube_beside_or_above_plate_is_not_on() {
        let plate = Iso::translation(0.45, 0.1, 0.006);
        // On the table next to the plate.
        assert!(!on_top(&CUBE, &Iso::translation(0.45, -0.05, 0.02), &PLATE, &plate));
        // Over the plate but lifted 10 cm (held in the gripper).
        assert!(!on_top(&CUBE, &Iso::translation(0.45, 0.1, 0.13), &PLATE, &plate));
        // Over the rim.
        assert!(!on_top(&CUBE, &Iso::translation(0.45, 0.18, 0.032), &PLATE, &plate));
    }
}
