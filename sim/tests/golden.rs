//! Golden images: a fixed scene (robot at home, red cube, plate, textured wood table, backdrop) in
//! the default look and in a recoloured/retextured variant, rendered with shadows and 4× MSAA and
//! compared with references committed under `sim/tests/golden/`.
//!
//! Threshold: PSNR ≥ 40 dB on the adapter CI uses (lavapipe, Vulkan); 25 dB on any other adapter,
//! whose rasterisation rules and filtering differ in the last bits. `H2R_BLESS=1` rewrites the
//! references (then look at them before committing).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use h2r_sim::math::Iso;
use h2r_sim::physics::{ObjectSpec, Shape, SimConfig, SimWorld, TableSpec};
use h2r_sim::render::{Camera, MaterialLibrary, RenderSettings, Renderer, RgbImage};
use h2r_sim::robot::{load_urdf, XARM7_HOME};
use h2r_sim::scene_fill::{robot_scene, SceneLook};

fn world() -> SimWorld {
    let model = Arc::new(load_urdf(&h2r_sim::xarm7_urdf()).unwrap());
    let mut w = SimWorld::new(model, &SimConfig::default(), &TableSpec::default(), &XARM7_HOME).unwrap();
    let cube = ObjectSpec {
        name: "cube".into(),
        shape: Shape::Box { size: [0.05; 3] },
        mass: 0.05,
        friction: 0.6,
        rgba: [0.8, 0.08, 0.06, 1.0],
        material: Some("red_plastic".into()),
    };
    let plate = ObjectSpec {
        name: "plate".into(),
        shape: Shape::Cylinder { radius: 0.085, height: 0.012 },
        mass: 0.3,
        friction: 0.6,
        rgba: [0.9, 0.9, 0.9, 1.0],
        material: Some("white_ceramic".into()),
    };
    w.add_object(&cube, &Iso::translation(0.45, -0.12, 0.025));
    w.add_object(&plate, &Iso::translation(0.45, 0.14, 0.006));
    w
}

fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let mse: f64 = a.data.iter().zip(&b.data).map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2)).sum::<f64>()
        / a.data.len() as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

fn golden_path(name: &str) -> PathBuf {
    // `cargo test` sets CARGO_MANIFEST_DIR when it runs the test, too: prefer that to the path
    // compiled in, which names another clone when the shared build folder's binary came from it.
    let dir =
        std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    dir.join("tests").join("golden").join(name)
}

fn check(renderer: &mut Renderer, look: &SceneLook, name: &str) {
    let w = world();
    let lib = MaterialLibrary::load_default().unwrap();
    let specs: Vec<ObjectSpec> = w.objects.iter().map(|o| o.spec.clone()).collect();
    let resolved = look.resolve(&lib, &specs).unwrap();
    let scene = robot_scene(&w, &resolved);
    let cam = Camera::default_third_person();
    let img = renderer.render(&scene, &cam).unwrap().rgb;
    let again = renderer.render(&scene, &cam).unwrap().rgb;
    assert_eq!(img, again, "{name}: the same scene rendered twice differs");
    let path = golden_path(name);
    if std::env::var("H2R_BLESS").is_ok_and(|v| v == "1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        img.save_png(&path).unwrap();
        println!("blessed {}", path.display());
        return;
    }
    if let Ok(dir) = std::env::var("H2R_TEST_OUT") {
        img.save_png(&Path::new(&dir).join(name)).unwrap();
    }
    let reference = RgbImage::load_png(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (run with H2R_BLESS=1 to create it)", path.display()));
    let a = renderer.adapter();
    let ci_adapter = a.backend == "Vulkan" && a.name.contains("llvmpipe");
    let limit = if ci_adapter { 40.0 } else { 25.0 };
    let p = psnr(&img, &reference);
    println!("{name}: PSNR {p:.1} dB vs the reference (limit {limit} dB on {a})");
    assert!(p >= limit, "{name}: PSNR {p:.1} dB < {limit} dB");
}

#[test]
fn golden_default_and_variant_looks() {
    let mut r = Renderer::with_settings(RenderSettings::default()).unwrap();
    check(&mut r, &SceneLook::default(), "home_cube_plate.png");
    // Appearance is data: another table, wall, floor and object materials by name, no code change.
    let variant = SceneLook {
        table: "table_fabric_grey".into(),
        wall: "wall_checker".into(),
        floor: "floor_marble".into(),
        objects: [("cube".to_string(), "checker_red_white".to_string()), ("plate".into(), "brushed_metal".into())]
            .into_iter()
            .collect(),
        ..SceneLook::default()
    };
    check(&mut r, &variant, "home_cube_plate_variant.png");
}

#[test]
fn golden_images_differ_between_looks() {
    // A guard on the comparison itself: the two references are far apart, so a renderer that ignored
    // the look would fail the test above.
    let a = RgbImage::load_png(&golden_path("home_cube_plate.png")).unwrap();
    let b = RgbImage::load_png(&golden_path("home_cube_plate_variant.png")).unwrap();
    assert!(psnr(&a, &b) < 20.0);
}
