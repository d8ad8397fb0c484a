//! MP4 (H.264) videos decoded to RGB frames, for training on the datasets' videos. The container is
//! read here (the boxes a non-fragmented MP4 needs: `moov/trak/mdia/{mdhd, minf/stbl/{stsd, stts,
//! stsc, stsz, stco|co64}}`), the video by OpenH264's decoder. Any other codec (LeRobot's own
//! default is AV1) is a clear error naming the file and the codec.

use std::path::{Path, PathBuf};

use openh264::decoder::{DecodedYUV, Decoder};
use openh264::formats::YUVSource;

pub use h2r_types::RgbImage;

/// A video that could not be read or decoded.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("video {path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("video {path}: the codec is `{codec}`, not H.264 (avc1); re-encode it with libx264 to read it here")]
    Codec { path: PathBuf, codec: String },
    #[error("cannot read video {path}: {message}")]
    Io { path: PathBuf, message: String },
}

/// A decoded video: its frames in order and its frame rate.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedVideo {
    /// Frames per second from the track's timing (the first sample's duration).
    pub fps: f64,
    pub frames: Vec<RgbImage>,
}

/// An ISO base media box: its four-character type and its payload (after the header).
struct Mp4Box<'a> {
    kind: [u8; 4],
    body: &'a [u8],
}

fn boxes(mut data: &[u8]) -> Result<Vec<Mp4Box<'_>>, String> {
    let mut out = Vec::new();
    while !data.is_empty() {
        if data.len() < 8 {
            return Err("a box header is cut short".into());
        }
        let size32 = u32::from_be_bytes([data[0], data[1], data[2], data[3]]) as u64;
        let kind = [data[4], data[5], data[6], data[7]];
        let (header, size) = match size32 {
            1 => {
                if data.len() < 16 {
                    return Err("a 64-bit box header is cut short".into());
                }
                let mut b = [0u8; 8];
                b.copy_from_slice(&data[8..16]);
                (16usize, u64::from_be_bytes(b))
            }
            0 => (8usize, data.len() as u64),
            s => (8usize, s),
        };
        if size < header as u64 || size > data.len() as u64 {
            return Err(format!(
                "box `{}` claims {size} bytes, {} are left",
                String::from_utf8_lossy(&kind),
                data.len()
            ));
        }
        out.push(Mp4Box { kind, body: &data[header..size as usize] });
        data = &data[size as usize..];
    }
    Ok(out)
}

fn child<'a>(parent: &'a [u8], kind: &[u8; 4]) -> Result<&'a [u8], String> {
    boxes(parent)?
        .into_iter()
        .find(|b| &b.kind == kind)
        .map(|b| b.body)
        .ok_or_else(|| format!("no `{}` box", String::from_utf8_lossy(kind)))
}

fn be32(b: &[u8], at: usize) -> Result<u32, String> {
    b.get(at..at + 4).map(|s| u32::from_be_bytes([s[0], s[1], s[2], s[3]])).ok_or_else(|| "a table is cut short".into())
}

fn be64(b: &[u8], at: usize) -> Result<u64, String> {
    let s = b.get(at..at + 8).ok_or("a table is cut short")?;
    let mut a = [0u8; 8];
    a.copy_from_slice(s);
    Ok(u64::from_be_bytes(a))
}

/// The video track's codec setup and where its samples lie in the file.
struct Track {
    /// SPS and PPS NAL units (from `avcC`).
    parameter_sets: Vec<Vec<u8>>,
    /// Bytes of each NAL unit's length prefix in the samples.
    length_size: usize,
    /// (offset, size) of every sample, in decoding order.
    samples: Vec<(u64, u32)>,
    fps: f64,
}

fn video_track(file: &[u8]) -> Result<Result<Track, String>, String> {
    let moov = child(file, b"moov")?;
    for trak in boxes(moov)?.into_iter().filter(|b| &b.kind == b"trak") {
        let mdia = child(trak.body, b"mdia")?;
        let hdlr = child(mdia, b"hdlr")?;
        if hdlr.get(8..12) != Some(b"vide".as_slice()) {
            continue;
        }
        let mdhd = child(mdia, b"mdhd")?;
        let timescale = if mdhd.first() == Some(&1) { be32(mdhd, 20)? } else { be32(mdhd, 12)? };
        let stbl = child(child(mdia, b"minf")?, b"stbl")?;
        // stsd: version/flags, entry count, then the first sample entry (a box).
        let stsd = child(stbl, b"stsd")?;
        let entry = boxes(stsd.get(8..).ok_or("`stsd` is cut short")?)?.into_iter().next().ok_or("`stsd` is empty")?;
        if &entry.kind != b"avc1" && &entry.kind != b"avc3" {
            return Ok(Err(String::from_utf8_lossy(&entry.kind).into_owned()));
        }
        // A visual sample entry has 78 bytes before its child boxes.
        let avcc = child(entry.body.get(78..).ok_or("`avc1` is cut short")?, b"avcC")?;
        let length_size = usize::from(avcc.get(4).ok_or("`avcC` is cut short")? & 3) + 1;
        let mut parameter_sets = Vec::new();
        let mut at = 5;
        for mask in [0x1f_u8, 0xff] {
            let count = usize::from(avcc.get(at).ok_or("`avcC` is cut short")? & mask);
            at += 1;
            for _ in 0..count {
                let len = usize::from(u16::from_be_bytes([
                    *avcc.get(at).ok_or("`avcC` is cut short")?,
                    *avcc.get(at + 1).ok_or("`avcC` is cut short")?,
                ]));
                parameter_sets.push(avcc.get(at + 2..at + 2 + len).ok_or("`avcC` is cut short")?.to_vec());
                at += 2 + len;
            }
        }
        // Sample sizes.
        let stsz = child(stbl, b"stsz")?;
        let (fixed, count) = (be32(stsz, 4)?, be32(stsz, 8)? as usize);
        let sizes: Vec<u32> = (0..count)
            .map(|i| if fixed != 0 { Ok(fixed) } else { be32(stsz, 12 + 4 * i) })
            .collect::<Result<_, _>>()?;
        // Chunk offsets.
        let offsets: Vec<u64> = match child(stbl, b"stco") {
            Ok(stco) => {
                (0..be32(stco, 4)? as usize).map(|i| be32(stco, 8 + 4 * i).map(u64::from)).collect::<Result<_, _>>()?
            }
            Err(_) => {
                let co64 = child(stbl, b"co64")?;
                (0..be32(co64, 4)? as usize).map(|i| be64(co64, 8 + 8 * i)).collect::<Result<_, _>>()?
            }
        };
        // Samples per chunk: runs of (first chunk, samples per chunk).
        let stsc = child(stbl, b"stsc")?;
        let runs: Vec<(usize, usize)> = (0..be32(stsc, 4)? as usize)
            .map(|i| Ok((be32(stsc, 8 + 12 * i)? as usize, be32(stsc, 12 + 12 * i)? as usize)))
            .collect::<Result<_, String>>()?;
        let mut samples = Vec::with_capacity(count);
        let mut next = 0usize;
        for (c, &offset) in offsets.iter().enumerate() {
            let per = runs.iter().rev().find(|(first, _)| *first <= c + 1).map_or(0, |r| r.1);
            let mut at = offset;
            for _ in 0..per {
                let Some(&size) = sizes.get(next) else { break };
                samples.push((at, size));
                at += u64::from(size);
                next += 1;
            }
        }
        if samples.len() != count {
            return Err(format!("the sample tables place {} of {count} samples", samples.len()));
        }
        let stts = child(stbl, b"stts")?;
        let delta = if be32(stts, 4)? > 0 { be32(stts, 12)? } else { 0 };
        let fps = if delta > 0 { f64::from(timescale) / f64::from(delta) } else { 0.0 };
        return Ok(Ok(Track { parameter_sets, length_size, samples, fps }));
    }
    Err("no video track".into())
}

/// Decodes every frame of the H.264 MP4 at `path` to RGB.
pub fn decode_mp4(path: &Path) -> Result<DecodedVideo, VideoError> {
    let file = std::fs::read(path).map_err(|e| VideoError::Io { path: path.into(), message: e.to_string() })?;
    let format = |message: String| VideoError::Format { path: path.into(), message };
    let track = match video_track(&file).map_err(format)? {
        Ok(t) => t,
        Err(codec) => return Err(VideoError::Codec { path: path.into(), codec }),
    };
    let mut decoder = Decoder::new().map_err(|e| format(format!("cannot start the H.264 decoder: {e}")))?;
    let mut frames = Vec::with_capacity(track.samples.len());
    let mut annexb = Vec::new();
    for ps in &track.parameter_sets {
        annexb.extend_from_slice(&[0, 0, 0, 1]);
        annexb.extend_from_slice(ps);
    }
    let push = |yuv: &DecodedYUV<'_>, frames: &mut Vec<RgbImage>| {
        let (w, h) = yuv.dimensions();
        let mut data = vec![0u8; w * h * 3];
        yuv.write_rgb8(&mut data);
        frames.push(RgbImage { width: w as u32, height: h as u32, data });
    };
    for (i, &(offset, size)) in track.samples.iter().enumerate() {
        let sample = usize::try_from(offset)
            .ok()
            .and_then(|o| file.get(o..o + size as usize))
            .ok_or_else(|| format(format!("sample {i} lies beyond the end of the file")))?;
        // Length-prefixed NAL units to Annex B start codes.
        let mut at = 0;
        while at < sample.len() {
            let len = sample
                .get(at..at + track.length_size)
                .ok_or_else(|| format(format!("sample {i}: a NAL length is cut short")))?
                .iter()
                .fold(0usize, |acc, b| acc << 8 | usize::from(*b));
            at += track.length_size;
            let nal = sample.get(at..at + len).ok_or_else(|| format(format!("sample {i}: a NAL unit is cut short")))?;
            annexb.extend_from_slice(&[0, 0, 0, 1]);
            annexb.extend_from_slice(nal);
            at += len;
        }
        if let Some(yuv) = decoder.decode(&annexb).map_err(|e| format(format!("sample {i}: {e}")))? {
            push(&yuv, &mut frames);
        }
        annexb.clear();
    }
    for yuv in decoder.flush_remaining().map_err(|e| format(format!("flushing the decoder: {e}")))? {
        push(&yuv, &mut frames);
    }
    if frames.len() != track.samples.len() {
        return Err(format(format!("decoded {} frames of {} samples", frames.len(), track.samples.len())));
    }
    Ok(DecodedVideo { fps: track.fps, frames })
}
