//! Our HDF5 writer's files read back in h5py (libhdf5), the reader the Human2Robot authors' code
//! uses: nested groups, every element type, odd shapes, exact values. `scripts/test` installs
//! Debian's python3-h5py; `H2R_PYTHON` names another interpreter that has h5py.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use h2r_data::hdf5::{Dtype, Hdf5Writer};

fn python() -> String {
    std::env::var("H2R_PYTHON").unwrap_or_else(|_| "/usr/bin/python3".into())
}

#[test]
fn h5py_reads_groups_types_shapes_and_values() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("episode_0.hdf5");
    let mut w = Hdf5Writer::new();
    let img: Vec<u8> = (0..3 * 5 * 7 * 3).map(|i| (i * 37 % 256) as u8).collect();
    w.dataset("/cam_data/human_camera", Dtype::U8, &[3, 5, 7, 3], img.clone()).unwrap();
    w.dataset("/cam_data/robot_camera", Dtype::U8, &[3, 5, 7, 3], img.iter().map(|v| 255 - v).collect()).unwrap();
    let pos: Vec<f32> = (0..18).map(|i| i as f32 * 0.25 - 1.0).collect();
    w.f32("/end_position", &[3, 6], &pos).unwrap();
    w.f64("/timestamp", &[3], &[0.0, 1.0 / 30.0, 2.0 / 30.0]).unwrap();
    w.i64("/step", &[3], &[0, 1, -2]).unwrap();
    w.f32("/deep/er/still", &[1], &[f32::MAX]).unwrap();
    w.write(&path).unwrap();

    let script = r#"
import sys, h5py, numpy as np
f = h5py.File(sys.argv[1], "r")
names = []
f.visit(names.append)
print(sorted(names))
h = f["/cam_data/human_camera"]
assert h.dtype == np.uint8 and h.shape == (3, 5, 7, 3), (h.dtype, h.shape)
assert (h[()].ravel() == (np.arange(315) * 37 % 256)).all()
assert (f["cam_data/robot_camera"][()].astype(int) == 255 - h[()].astype(int)).all()
p = f["end_position"]
assert p.dtype == np.float32 and p.shape == (3, 6)
assert np.array_equal(p[()].ravel(), np.arange(18, dtype=np.float32) * 0.25 - 1.0)
t = f["timestamp"]
assert t.dtype == np.float64 and np.array_equal(t[()], np.array([0, 1, 2]) / 30.0)
s = f["step"]
assert s.dtype == np.int64 and list(s[()]) == [0, 1, -2]
assert f["deep/er/still"][0] == np.finfo(np.float32).max
print("ok")
"#;
    let out = Command::new(python())
        .args(["-c", script, path.to_str().unwrap()])
        .output()
        .expect("python3 with h5py (scripts/test installs python3-h5py; or set H2R_PYTHON)");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains("ok"), "h5py could not read our file:\n{text}");
    assert!(text.contains("'cam_data/human_camera'") && text.contains("'deep/er/still'"), "{text}");
}
