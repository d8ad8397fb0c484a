//! Paired human/robot episodes: live retargeting of scripted human demonstrations completes the
//! robot task by friction grasps, and the two views stay aligned.
#![allow(clippy::unwrap_used)]

use h2r_eval::paired::run_paired;
use h2r_eval::Env;
use h2r_scenes::{load_task, tasks_dir, Axis, EpisodeSpec};
use h2r_sim::hand::INDEX_MCP;
use h2r_sim::render::{Camera, MaterialLibrary, Outputs, Renderer};
use h2r_sim::scene_fill::{human_scene, robot_scene, SceneLook};
use nalgebra::Point3;

#[test]
fn live_retargeting_solves_pick_place_and_the_views_align() {
    let task = load_task(&tasks_dir(), "pick_place_cube").unwrap();
    let mut env = Env::bundled(false).unwrap();
    let cam = Camera::default_third_person();
    let n = 10;
    let mut ok = 0;
    let mut worst_px: f64 = 0.0;
    for i in 0..n {
        let spec = EpisodeSpec::sample(&task, Axis::Seen, i, 21).unwrap();
        let mut px_max: f64 = 0.0;
        let ep = run_paired(&mut env, &task, &spec, |human, env, _| {
            let robot = env.world()?;
            // The hand's index MCP in the human view vs the TCP in the robot view (same camera).
            let mcp = human.hand_model.keypoints(&human.hand)[INDEX_MCP];
            let tcp = robot.tcp_pose().translation.vector;
            let (u1, v1, _) = cam.project(&mcp).unwrap();
            let (u2, v2, _) = cam.project(&Point3::from(tcp)).unwrap();
            px_max = px_max.max((u1 - u2).hypot(v1 - v2));
            Ok(())
        })
        .unwrap();
        println!(
            "episode {i}: success {} (once {}), latency {:.0} ms, {} frames, MCP–TCP ≤ {px_max:.1} px",
            ep.success,
            ep.success_once,
            ep.latency_s * 1e3,
            ep.frames.len()
        );
        ok += u32::from(ep.success);
        worst_px = worst_px.max(px_max);
    }
    println!("{ok}/{n} robot successes; worst MCP–TCP distance {worst_px:.1} px");
    assert!(ok * 10 >= n * 9, "{ok}/{n}");
}

#[test]
fn live_retargeting_writes_play_strokes_with_the_held_pen() {
    // The hand grips the standing pen, lifts it and draws the episode's random strokes; the robot's
    // pen, gripped by friction, must trace at least 12 cm on the desk.
    let task = load_task(&tasks_dir(), "handwriting_play").unwrap();
    let mut env = Env::bundled(false).unwrap();
    for i in 0..3 {
        let spec = EpisodeSpec::sample(&task, Axis::Seen, i, 5).unwrap();
        let mut pen_down_frames = 0;
        let ep = run_paired(&mut env, &task, &spec, |human, _, _| {
            // The human's pen is held by the pinch while it writes.
            pen_down_frames += u32::from(human.held().is_some());
            Ok(())
        })
        .unwrap();
        println!("episode {i}: success {}, {} frames, pen held {pen_down_frames}", ep.success, ep.frames.len());
        assert!(ep.success, "episode {i}: the robot's pen traced too little");
        assert!(pen_down_frames > 150, "episode {i}: the hand held the pen for {pen_down_frames} frames");
    }
}

#[test]
fn a_paired_frame_renders_both_views() {
    let task = load_task(&tasks_dir(), "pick_place_cube").unwrap();
    let mut env = Env::bundled(false).unwrap();
    let spec = EpisodeSpec::sample(&task, Axis::Seen, 0, 3).unwrap();
    let lib = MaterialLibrary::load_default().unwrap();
    let mut r = Renderer::new().unwrap();
    let cam = Camera::default_third_person();
    let out = std::env::var("H2R_TEST_OUT").ok();
    run_paired(&mut env, &task, &spec, |human, env, rec| {
        let robot = env.world()?;
        if rec.frame % 40 == 0 {
            let specs: Vec<_> = robot.objects.iter().map(|o| o.spec.clone()).collect();
            let look = SceneLook::default().resolve(&lib, &specs).unwrap();
            let h = r.render_cameras(&human_scene(human, &look), &[cam], Outputs::ALL).unwrap();
            let ro = r.render_cameras(&robot_scene(robot, &look), &[cam], Outputs::RGB).unwrap();
            let hand_px = h[0].ids.as_ref().unwrap().iter().filter(|i| **i == h2r_sim::scene_fill::ID_HAND).count();
            assert!(hand_px > 200, "frame {}: the hand covers {hand_px} px", rec.frame);
            if let Some(d) = &out {
                h[0].rgb.save_png(&std::path::Path::new(d).join(format!("human_{:03}.png", rec.frame))).unwrap();
                ro[0].rgb.save_png(&std::path::Path::new(d).join(format!("robot_{:03}.png", rec.frame))).unwrap();
            }
        }
        Ok(())
    })
    .unwrap();
}

/// A paired generation's frames drawn over kept ones (the renderer's default) equal frames drawn
/// afresh, bit for bit, both views, as `h2r generate` draws them (the human then the robot scene
/// on one renderer, each episode's camera and look). push_plate #0 of the validation seed had 30
/// robot frames off by up to 40 levels at the plate's edge while the fill pass was a scissored
/// full-screen triangle (llvmpipe let it write the column left of the scissor); pick_place_cup #0
/// had its hand over the table's shadowed part.
#[test]
fn paired_frames_drawn_over_kept_ones_equal_frames_drawn_afresh() {
    let mut env = Env::bundled(false).unwrap();
    let mut kept = Renderer::new().unwrap();
    let mut fresh = Renderer::new().unwrap();
    fresh.set_reuse(false);
    for (task, i) in [("push_plate", 0), ("pick_place_cup", 0)] {
        let task = load_task(&tasks_dir(), task).unwrap();
        let spec = EpisodeSpec::sample(&task, Axis::Seen, i, 200).unwrap();
        let mut frame = 0;
        run_paired(&mut env, &task, &spec, |human, env, _| {
            let (look, cam) = (env.episode_look()?, *env.episode_camera()?);
            for (side, scene) in [("human", human_scene(human, look)), ("robot", robot_scene(env.world()?, look))] {
                let k = kept.render_cameras(&scene, &[cam], Outputs::RGB)?;
                let n = fresh.render_cameras(&scene, &[cam], Outputs::RGB)?;
                let differ = k[0].rgb.data.iter().zip(&n[0].rgb.data).filter(|(a, b)| a != b).count();
                assert_eq!(differ, 0, "{} #{i}, frame {frame}, {side}: {differ} bytes differ", task.name);
            }
            frame += 1;
            Ok(())
        })
        .unwrap();
    }
    let s = kept.reuse_stats();
    println!("{s:?}: {:.2} of the pixels drawn", s.pixels_drawn as f64 / s.pixels as f64);
    // Both views were drawn over kept frames (the hand's capsules change length, so their
    // meshes, every frame: they count as changed instances), each episode's first frames whole.
    assert!(s.views > 0 && s.pixels_drawn * 10 < s.pixels * 9, "{s:?}");
    assert!(s.drawn_whole * 20 < s.views, "{s:?}");
}
