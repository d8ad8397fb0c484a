//! The human workspace: the same table and objects as the robot's, no robot, and the hand proxy as
//! kinematic capsules that push objects. A firm pinch around an object holds it (the object follows
//! the pinch kinematically until the pinch opens): the human side is only filmed, so its grasps need
//! not be physical; the robot side always grasps by friction.

use rapier3d::prelude::*;

use crate::hand::{HandModel, HandPose, INDEX_TIP, THUMB_TIP};
use crate::math::{from_rapier, to_rapier, Iso};
use crate::physics::{groups, insert_object, insert_table, ObjectSpec, SimConfig, SimObject, TableSpec};

/// The simulated human workspace.
pub struct HumanWorld {
    pub physics: PhysicsWorld,
    pub table: TableSpec,
    pub objects: Vec<SimObject>,
    pub hand_model: HandModel,
    pub hand: HandPose,
    cfg: SimConfig,
    hand_bodies: Vec<RigidBodyHandle>,
    /// Held object: index and its pose in the pinch frame.
    held: Option<(usize, Iso)>,
    pub frame: u32,
}

impl std::fmt::Debug for HumanWorld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HumanWorld").field("objects", &self.objects.len()).field("frame", &self.frame).finish()
    }
}

/// An object is held when the fingertips close to within this margin of its width around it, and
/// let go when they open wider than width + `RELEASE_MARGIN`.
const HOLD_MARGIN: f64 = 0.01;
const RELEASE_MARGIN: f64 = 0.016;

/// Width of an object across a pinch (its smallest horizontal extent).
#[must_use]
pub fn pinch_width(shape: &crate::physics::Shape) -> f64 {
    use crate::physics::Shape;
    match shape {
        Shape::Box { size } => size[0].min(size[1]),
        Shape::Cylinder { radius, .. }
        | Shape::Sphere { radius }
        | Shape::Capsule { radius, .. }
        | Shape::Cup { radius, .. }
        | Shape::Chain { radius, .. } => 2.0 * radius,
    }
}

impl HumanWorld {
    pub fn new(cfg: &SimConfig, table: &TableSpec, hand_model: HandModel, hand: HandPose) -> Self {
        let mut physics = cfg.physics_world();
        insert_table(&mut physics, table);
        let mut hand_bodies = Vec::new();
        for c in hand_model.capsules(&hand) {
            let (pose, len) = c.pose_and_length();
            let body =
                physics.bodies.insert(RigidBodyBuilder::kinematic_position_based().pose(to_rapier(&pose)).build());
            let col = ColliderBuilder::capsule_z((len / 2.0) as f32, c.radius as f32)
                .friction(0.8)
                .collision_groups(groups::arm())
                .build();
            physics.colliders.insert_with_parent(col, body, &mut physics.bodies);
            hand_bodies.push(body);
        }
        Self {
            physics,
            table: table.clone(),
            objects: Vec::new(),
            hand_model,
            hand,
            cfg: cfg.clone(),
            hand_bodies,
            held: None,
            frame: 0,
        }
    }

    pub fn add_object(&mut self, spec: &ObjectSpec, pose: &Iso) -> usize {
        self.objects.push(insert_object(&mut self.physics, spec, pose));
        self.objects.len() - 1
    }

    /// The pinch frame: at the midpoint of thumb and index tips, oriented like the wrist.
    #[must_use]
    pub fn pinch_frame(&self, pose: &HandPose) -> Iso {
        let k = self.hand_model.keypoints(pose);
        let mid = nalgebra::center(&k[THUMB_TIP], &k[INDEX_TIP]);
        Iso::from_parts(mid.coords.into(), pose.wrist.to_iso().rotation)
    }

    /// The held object, if any.
    #[must_use]
    pub fn held(&self) -> Option<usize> {
        self.held.map(|(i, _)| i)
    }

    /// Moves the hand to `pose` over one control frame (kinematic bodies interpolated over the
    /// sub-steps), updates the hold, and steps the world.
    pub fn step_frame(&mut self, pose: &HandPose) {
        let from: Vec<(Iso, f64)> = self.hand_model.capsules(&self.hand).iter().map(|c| c.pose_and_length()).collect();
        let to: Vec<(Iso, f64)> = self.hand_model.capsules(pose).iter().map(|c| c.pose_and_length()).collect();
        // Hold: start when the pinch closes with an object's centre between the fingertips; end when
        // the pinch opens.
        let pinch_to = self.pinch_frame(pose);
        let k = self.hand_model.keypoints(pose);
        let gap = (k[THUMB_TIP] - k[INDEX_TIP]).norm();
        if self.held.is_none() && pose.pinch > 0.2 {
            let best = self
                .objects
                .iter()
                .enumerate()
                .map(|(i, o)| (i, (o.pose(&self.physics).translation.vector - pinch_to.translation.vector).norm()))
                .filter(|(i, d)| {
                    let w = pinch_width(&self.objects[*i].spec.shape);
                    gap <= w + HOLD_MARGIN && *d < 0.6 * w + 0.01
                })
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, _)) = best {
                let rel = pinch_to.inverse() * self.objects[i].pose(&self.physics);
                self.held = Some((i, rel));
                let b = &mut self.physics.bodies[self.objects[i].body];
                b.set_body_type(RigidBodyType::KinematicPositionBased, true);
            }
        } else if self.held.is_some_and(|(i, _)| gap > pinch_width(&self.objects[i].spec.shape) + RELEASE_MARGIN) {
            if let Some((i, _)) = self.held.take() {
                let b = &mut self.physics.bodies[self.objects[i].body];
                b.set_body_type(RigidBodyType::Dynamic, true);
                b.set_linvel(Vector::ZERO, true);
                b.set_angvel(Vector::ZERO, true);
            }
        }
        let pinch_from = self.pinch_frame(&self.hand);
        let n = self.cfg.substeps.max(1);
        for s in 1..=n {
            let t = f64::from(s) / f64::from(n);
            for (k, body) in self.hand_bodies.iter().enumerate() {
                let p = from[k].0.lerp_slerp(&to[k].0, t);
                self.physics.bodies[*body].set_next_kinematic_position(to_rapier(&p));
            }
            if let Some((i, rel)) = self.held {
                let p = pinch_from.lerp_slerp(&pinch_to, t) * rel;
                self.physics.bodies[self.objects[i].body].set_next_kinematic_position(to_rapier(&p));
            }
            self.physics.step();
        }
        self.hand = pose.clone();
        self.frame += 1;
    }

    /// Pose of object `i`.
    #[must_use]
    pub fn object_pose(&self, i: usize) -> Iso {
        from_rapier(self.physics.bodies[self.objects[i].body].position())
    }

    #[must_use]
    pub fn time(&self) -> f64 {
        f64::from(self.frame) * self.cfg.frame_dt()
    }
}
