//! The headless renderer: the robot scene renders, is repeatable, and the camera model agrees with
//! the pixels (the cube's projected centre lies on the rendered cube's centroid).
#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use h2r_sim::math::Iso;
use h2r_sim::physics::{ObjectSpec, Shape, SimConfig, SimWorld, TableSpec};
use h2r_sim::render::{Camera, RenderSettings, Renderer};
use h2r_sim::robot::{load_urdf, XARM7_HOME};
use h2r_sim::scene_fill::{robot_scene, ResolvedLook, ID_FIRST_OBJECT, ID_ROBOT};
use nalgebra::Point3;

fn world_with_cube(x: f64, y: f64) -> SimWorld {
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf()).unwrap());
    let mut w = SimWorld::new(model, &SimConfig::default(), &TableSpec::default(), &XARM7_HOME).unwrap();
    w.add_object(
        &ObjectSpec {
            name: "cube".into(),
            shape: Shape::Box { size: [0.04; 3] },
            mass: 0.04,
            friction: 0.6,
            rgba: [0.8, 0.08, 0.06, 1.0],
            material: None,
        },
        &Iso::translation(x, y, 0.02),
    );
    w
}

#[test]
fn cube_centroid_matches_projection_and_render_repeats() {
    let mut r = Renderer::new().unwrap();
    let cam = Camera::default_third_person();
    for (x, y) in [(0.45, 0.1), (0.55, -0.15), (0.35, 0.2)] {
        let w = world_with_cube(x, y);
        let scene = robot_scene(&w, &ResolvedLook::default_for(&w).unwrap());
        let f = r.render(&scene, &cam).unwrap();
        let ids = f.ids.as_ref().unwrap();
        if let Ok(dir) = std::env::var("H2R_TEST_OUT") {
            f.rgb.save_png(&std::path::Path::new(&dir).join(format!("cube_{x}_{y}.png"))).unwrap();
        }
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
        for (i, id) in ids.iter().enumerate() {
            if *id == ID_FIRST_OBJECT {
                sx += (i % 424) as f64 + 0.5;
                sy += (i / 424) as f64 + 0.5;
                n += 1.0;
            }
        }
        assert!(n > 50.0, "cube covers only {n} px");
        let (u, v, _) = cam.project(&Point3::new(x, y, 0.02)).unwrap();
        let d = ((sx / n - u).powi(2) + (sy / n - v).powi(2)).sqrt();
        println!(
            "cube at ({x}, {y}): centroid ({:.1}, {:.1}) vs projection ({u:.1}, {v:.1}): {d:.2} px",
            sx / n,
            sy / n
        );
        assert!(d < 3.0, "centroid {d} px from the projection");
        // The robot is in view, and the same scene renders identically.
        assert!(ids.iter().filter(|i| **i == ID_ROBOT).count() > 1000);
        let again = r.render(&scene, &cam).unwrap();
        assert_eq!(f.rgb, again.rgb);
    }
}

#[test]
fn depth_of_cube_top_matches_geometry_and_mask_matches_colour() {
    // Single-sampled colour, so edge pixels are not blends of cube and table (the mask never is).
    let mut r = Renderer::with_settings(RenderSettings { msaa: 1, ..RenderSettings::default() }).unwrap();
    let cam = Camera::default_third_person();
    for (x, y) in [(0.45, 0.1), (0.52, -0.12)] {
        let w = world_with_cube(x, y);
        let f = r.render(&robot_scene(&w, &ResolvedLook::default_for(&w).unwrap()), &cam).unwrap();
        let (ids, depth) = (f.ids.as_ref().unwrap(), f.depth.as_ref().unwrap());
        // Depth at the pixel holding the top face's centre vs that point's optical-axis distance.
        let top = Point3::new(x, y, 0.04);
        let (u, v, z) = cam.project(&top).unwrap();
        let d = depth[v.floor() as usize * 424 + u.floor() as usize];
        println!("top-face depth {d:.4} m vs geometric {z:.4} m");
        assert!((f64::from(d) - z).abs() < 0.005, "depth {d} vs {z}");
        // Mask region vs the red pixels of the RGB image.
        let (mut inter, mut uni) = (0u32, 0u32);
        for (i, id) in ids.iter().enumerate() {
            let [rr, g, b] = [f.rgb.data[3 * i], f.rgb.data[3 * i + 1], f.rgb.data[3 * i + 2]];
            let red = rr > 100 && u32::from(rr) > 2 * u32::from(g) && u32::from(rr) > 2 * u32::from(b);
            let mask = *id == ID_FIRST_OBJECT;
            inter += u32::from(red && mask);
            uni += u32::from(red || mask);
        }
        let iou = f64::from(inter) / f64::from(uni.max(1));
        println!("cube mask IoU vs colour {iou:.3}");
        assert!(iou >= 0.95, "IoU {iou}");
    }
}

/// A unit cube as OBJ text (quads, no normals: the loader computes smooth ones).
const CUBE_OBJ: &str = "v -0.5 -0.5 -0.5\nv 0.5 -0.5 -0.5\nv 0.5 0.5 -0.5\nv -0.5 0.5 -0.5\n\
v -0.5 -0.5 0.5\nv 0.5 -0.5 0.5\nv 0.5 0.5 0.5\nv -0.5 0.5 0.5\n\
f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n";

#[test]
fn mesh_files_render_like_the_primitive_and_bad_ones_are_errors() {
    use h2r_sim::render::{Instance, Material, Outputs, RenderError, RenderScene};
    use h2r_sim::robot::Geometry;
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("cube.obj");
    std::fs::write(&obj, CUBE_OBJ).unwrap();
    let mut r = Renderer::with_settings(RenderSettings { msaa: 1, ..RenderSettings::default() }).unwrap();
    let cam = Camera::default_third_person();
    let scene_with = |g: Geometry| RenderScene {
        instances: vec![Instance {
            geometry: g,
            pose: Iso::translation(0.45, 0.0, 0.05),
            material: Material::matte([0.8, 0.1, 0.1, 1.0]),
            id: 7,
            casts_shadow: true,
        }],
        ..RenderScene::default()
    };
    let mask = |f: &h2r_sim::render::Frame| -> Vec<bool> { f.ids.as_ref().unwrap().iter().map(|i| *i == 7).collect() };
    let prim = r.render(&scene_with(Geometry::Box { size: [0.1; 3] }), &cam).unwrap();
    let mesh = r.render(&scene_with(Geometry::Mesh { path: obj.clone(), scale: [0.1; 3] }), &cam).unwrap();
    let (a, b) = (mask(&prim), mask(&mesh));
    let inter = a.iter().zip(&b).filter(|(x, y)| **x && **y).count();
    let uni = a.iter().zip(&b).filter(|(x, y)| **x || **y).count();
    let iou = inter as f64 / uni as f64;
    println!("OBJ cube vs box primitive mask IoU {iou:.4} ({uni} px)");
    assert!(uni > 300 && iou > 0.99, "IoU {iou}");

    // A missing and a corrupt mesh file: an error naming the file, no panic.
    for (name, content) in
        [("missing.obj", None), ("broken.obj", Some("v 1 2\nf 1 2 3\n")), ("bad.stl", Some("nonsense"))]
    {
        let p = dir.path().join(name);
        if let Some(c) = content {
            std::fs::write(&p, c).unwrap();
        }
        let e = r.render(&scene_with(Geometry::Mesh { path: p.clone(), scale: [1.0; 3] }), &cam).unwrap_err();
        assert!(matches!(e, RenderError::Mesh { .. }), "{e}");
        assert!(e.to_string().contains(name), "{e}");
    }
    // A camera of zero size is an error naming it.
    let mut bad = cam;
    bad.intrinsics.width = 0;
    let e = r.render_cameras(&scene_with(Geometry::Box { size: [0.1; 3] }), &[cam, bad], Outputs::RGB).unwrap_err();
    assert!(e.to_string().contains("camera 1") && e.to_string().contains("0×240"), "{e}");
}

#[test]
fn two_cameras_in_one_submission_match_single_renders() {
    use h2r_sim::render::Outputs;
    let mut r = Renderer::new().unwrap();
    let w = world_with_cube(0.45, 0.05);
    let scene = robot_scene(&w, &ResolvedLook::default_for(&w).unwrap());
    let a = Camera::default_third_person();
    let b = Camera::look_at(a.intrinsics, [1.2, -0.5, 0.8], [0.3, 0.0, 0.15]);
    let both = r.render_cameras(&scene, &[a, b], Outputs::ALL).unwrap();
    let only_b = r.render_cameras(&scene, &[b], Outputs::ALL).unwrap();
    assert_eq!(both[1].rgb, only_b[0].rgb);
    assert_eq!(both[1].ids, only_b[0].ids);
    assert_ne!(both[0].rgb, both[1].rgb);
    // Outputs on request: colour only leaves the others out.
    let rgb_only = r.render_cameras(&scene, &[a], Outputs::RGB).unwrap();
    assert!(rgb_only[0].ids.is_none() && rgb_only[0].depth.is_none());
    assert_eq!(rgb_only[0].rgb, both[0].rgb);
}

/// Drawing over kept frames (`Renderer::set_reuse`, on by default) gives the images of drawing every
/// frame afresh, bit for bit: the arm sweeping over the table (its shadow moving on it), a cube
/// pushed aside, a material and a mesh changed, an instance removed, two cameras in one call (one of them
/// seeing the background colour past the room), and two scenes alternating on one renderer as a
/// paired generation draws them; at 4× MSAA with and without shadows and single-sampled.
#[test]
fn frames_drawn_over_kept_ones_equal_frames_drawn_afresh() {
    use h2r_sim::math::down_rotation;
    use h2r_sim::physics::FrameCommand;
    use h2r_sim::render::{Intrinsics, Outputs};
    use nalgebra::Translation3;
    let front = Camera::default_third_person();
    let sky = Camera::look_at(Intrinsics::d435_424x240(), [1.2, 0.5, 0.9], [0.2, 0.0, 1.6]);
    let side = Camera::look_at(Intrinsics::d435_424x240(), [1.25, -0.45, 0.8], [0.3, 0.0, 0.18]);
    // The sky camera sees past the room: its image holds the background colour.
    {
        let w = world_with_cube(0.45, 0.1);
        let f =
            Renderer::new().unwrap().render(&robot_scene(&w, &ResolvedLook::default_for(&w).unwrap()), &sky).unwrap();
        let bg = f.ids.unwrap().iter().filter(|i| **i == 0).count();
        assert!(bg > 1000, "the sky camera sees {bg} background pixels");
    }
    for settings in [
        RenderSettings::default(),
        RenderSettings { shadows: false, ..RenderSettings::default() },
        RenderSettings { msaa: 1, ..RenderSettings::default() },
    ] {
        let mut kept = Renderer::with_settings(settings).unwrap();
        let mut fresh = Renderer::with_settings(settings).unwrap();
        fresh.set_reuse(false);
        assert!(kept.reuses(), "reuse unavailable on {}", kept.adapter());
        let mut a = world_with_cube(0.45, 0.1);
        let mut b = world_with_cube(0.5, -0.15);
        for f in 0..36 {
            let t = f64::from(f) * 0.08;
            let tcp = Iso::from_parts(
                Translation3::new(0.42 + 0.1 * t.cos(), 0.14 * t.sin(), 0.12 + 0.05 * (2.0 * t).sin()),
                down_rotation(0.3 * t.sin()),
            );
            a.step_frame(&FrameCommand { tcp, gripper: 0.0 });
            // The second world's arm pushes down and sideways through where its cube stands.
            let push = Iso::from_parts(Translation3::new(0.5, -0.15 + 0.004 * f64::from(f), 0.03), down_rotation(0.0));
            b.step_frame(&FrameCommand { tcp: push, gripper: 1.0 });
            let mut sa = robot_scene(&a, &ResolvedLook::default_for(&a).unwrap());
            let sb = robot_scene(&b, &ResolvedLook::default_for(&b).unwrap());
            if (12..20).contains(&f) {
                let cube = sa.instances.iter_mut().find(|i| i.id == ID_FIRST_OBJECT).unwrap();
                cube.material.base_color = [0.1, 0.3, 0.9, 1.0];
            }
            if (4..8).contains(&f) {
                // Another mesh for the same instance (as the hand's capsules change length).
                let cube = sa.instances.iter_mut().find(|i| i.id == ID_FIRST_OBJECT).unwrap();
                cube.geometry = h2r_sim::robot::Geometry::Box { size: [0.04 + 0.004 * f64::from(f); 3] };
            }
            if f >= 28 {
                sa.instances.retain(|i| i.id != ID_FIRST_OBJECT);
            }
            // The second world also from the front camera, with as many instances as the first
            // until its cube goes: two scenes of one view must keep a frame each.
            for (scene, cams) in [(&sa, vec![front, sky]), (&sb, vec![front, side])] {
                let k = kept.render_cameras(scene, &cams, Outputs::RGB).unwrap();
                let n = fresh.render_cameras(scene, &cams, Outputs::RGB).unwrap();
                for (c, (k, n)) in k.iter().zip(&n).enumerate() {
                    let differ = k.rgb.data.iter().zip(&n.rgb.data).filter(|(x, y)| x != y).count();
                    assert!(differ == 0, "{settings:?}, frame {f}, camera {c}: {differ} bytes differ");
                }
            }
        }
        let s = kept.reuse_stats();
        println!("{settings:?}: {s:?}, {:.2} of the pixels drawn", s.pixels_drawn as f64 / s.pixels as f64);
        // Every image went through a kept view; the front and side cameras' were drawn whole only
        // on their first frame and when an instance went (the sky camera's every frame: the arm's
        // shadow sweeps behind its eye), and far from every pixel was drawn again.
        assert_eq!(s.views, 36 * 4);
        assert!(s.drawn_whole <= 36 + 5, "{s:?}");
        assert!(s.pixels_drawn * 10 < s.pixels * 8, "{s:?}");
        assert_eq!(fresh.reuse_stats().views, 0);
    }
}
