//! MP4 decoding: videos written by the simulator's H.264 writer decode to the frames that went in
//! (to within the codec's loss), with their frame rate; broken files and other codecs get one clear
//! error naming the file.
#![allow(clippy::unwrap_used)]

use h2r_data::video::{decode_mp4, VideoError};
use h2r_sim::render::RgbImage;
use h2r_sim::video::Mp4Writer;

fn frame(w: u32, h: u32, k: u32) -> RgbImage {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            // A gradient with a bright square that moves one step per frame.
            let inside = (x / 8 == k % (w / 8)) && (y / 8 == 2);
            let v = if inside { 230 } else { ((x * 3 + y * 2) % 160) as u8 as u32 };
            data.extend_from_slice(&[v as u8, (255 - v) as u8 / 2, ((x + k * 5) % 200) as u8]);
        }
    }
    RgbImage { width: w, height: h, data }
}

fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    let mse: f64 = a.data.iter().zip(&b.data).map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2)).sum::<f64>()
        / a.data.len() as f64;
    10.0 * (255.0f64.powi(2) / mse.max(1e-12)).log10()
}

#[test]
fn written_videos_decode_to_their_frames_and_rate() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clip.mp4");
    let (w, h) = (96, 64);
    let frames: Vec<RgbImage> = (0..12).map(|k| frame(w, h, k)).collect();
    let mut writer = Mp4Writer::create(&path, w, h, 30.0).unwrap();
    for f in &frames {
        writer.push(f).unwrap();
    }
    writer.finish().unwrap();
    let video = decode_mp4(&path).unwrap();
    assert_eq!(video.frames.len(), frames.len());
    assert!((video.fps - 30.0).abs() < 1e-6, "fps {}", video.fps);
    for (k, (got, want)) in video.frames.iter().zip(&frames).enumerate() {
        assert_eq!((got.width, got.height), (w, h));
        let p = psnr(got, want);
        assert!(p > 28.0, "frame {k}: PSNR {p:.1} dB");
        if k == 0 {
            println!("frame 0: PSNR {p:.1} dB");
        }
    }
    // Frames are told apart: frame 3 is closer to its own source than to frame 7's.
    assert!(psnr(&video.frames[3], &frames[3]) > psnr(&video.frames[3], &frames[7]) + 3.0);
    // Same file, same bytes decoded.
    assert_eq!(decode_mp4(&path).unwrap(), video);
}

#[test]
fn broken_files_and_other_codecs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.mp4");
    assert!(matches!(decode_mp4(&missing), Err(VideoError::Io { .. })));
    // A truncated MP4 names the file.
    let path = dir.path().join("clip.mp4");
    let mut writer = Mp4Writer::create(&path, 64, 48, 30.0).unwrap();
    for k in 0..4 {
        writer.push(&frame(64, 48, k)).unwrap();
    }
    writer.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = decode_mp4(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.mp4"), "{e}");
    // Another codec: the same file with its sample entry renamed to AV1's.
    let i = bytes.windows(4).position(|w| w == b"avc1").unwrap();
    let mut av1 = bytes.clone();
    av1[i..i + 4].copy_from_slice(b"av01");
    let other = dir.path().join("av1.mp4");
    std::fs::write(&other, &av1).unwrap();
    let e = decode_mp4(&other).unwrap_err();
    assert!(matches!(&e, VideoError::Codec { codec, .. } if codec == "av01"), "{e}");
    assert!(e.to_string().contains("av1.mp4") && e.to_string().contains("not H.264"));
    // Not an MP4 at all.
    let junk = dir.path().join("junk.mp4");
    std::fs::write(&junk, b"this is not a video").unwrap();
    assert!(matches!(decode_mp4(&junk), Err(VideoError::Format { .. })));
}
