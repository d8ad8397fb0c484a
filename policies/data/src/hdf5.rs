//! A small HDF5 writer: nested groups and contiguous, uncompressed n-dimensional datasets of
//! `u8`, `i64`, `f32` and `f64`, enough for the per-episode files the Human2Robot authors' training
//! code reads (`/cam_data/human_camera`, `/end_position`, …). Files use the HDF5 1.8 format
//! (superblock version 2, version-2 object headers with Jenkins lookup3 checksums, groups with
//! compact link storage), which libhdf5 ≥ 1.8 and so h5py read.
//!
//! ```text
//! 0        superblock (48 bytes)
//! 48       object headers: the root group, then every group and dataset, depth first
//! …        each dataset's raw data, little endian, C order
//! ```

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Element types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    U8,
    I64,
    F32,
    F64,
}

impl Dtype {
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    /// The datatype message (version 1).
    fn message(self) -> Vec<u8> {
        let mut m = Vec::new();
        match self {
            Self::U8 | Self::I64 => {
                // Class 0 (fixed point); bit 3: signed; little endian.
                let signed = if self == Self::I64 { 0x08 } else { 0 };
                m.extend_from_slice(&[0x10, signed, 0, 0]);
                m.extend_from_slice(&(self.size() as u32).to_le_bytes());
                m.extend_from_slice(&0u16.to_le_bytes()); // bit offset
                m.extend_from_slice(&((self.size() * 8) as u16).to_le_bytes()); // precision
            }
            Self::F32 | Self::F64 => {
                // Class 1 (IEEE float), little endian, implied leading mantissa bit.
                let (sign, exp_loc, exp_size, mant_size, bias): (u8, u8, u8, u8, u32) =
                    if self == Self::F32 { (31, 23, 8, 23, 127) } else { (63, 52, 11, 52, 1023) };
                m.extend_from_slice(&[0x11, 0x20, sign, 0]);
                m.extend_from_slice(&(self.size() as u32).to_le_bytes());
                m.extend_from_slice(&0u16.to_le_bytes());
                m.extend_from_slice(&((self.size() * 8) as u16).to_le_bytes());
                m.extend_from_slice(&[exp_loc, exp_size, 0, mant_size]);
                m.extend_from_slice(&bias.to_le_bytes());
            }
        }
        m
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Hdf5Error {
    #[error("HDF5 dataset {path:?}: {message}")]
    Dataset { path: String, message: String },
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
}

#[derive(Debug)]
struct Dataset {
    dtype: Dtype,
    dims: Vec<u64>,
    data: Vec<u8>,
}

#[derive(Debug, Default)]
struct Group {
    groups: BTreeMap<String, Group>,
    datasets: BTreeMap<String, Dataset>,
}

/// An HDF5 file assembled in memory and written in one go ([`Hdf5Writer::write`]).
#[derive(Debug, Default)]
pub struct Hdf5Writer {
    root: Group,
}

const UNDEF: u64 = u64::MAX;
const SUPERBLOCK_LEN: u64 = 48;

impl Hdf5Writer {
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds dataset `path` (`/`-separated, groups created as needed) of `dims` elements of `dtype`
    /// from `data` (little endian, C order).
    pub fn dataset(&mut self, path: &str, dtype: Dtype, dims: &[u64], data: Vec<u8>) -> Result<(), Hdf5Error> {
        let bad = |m: String| Hdf5Error::Dataset { path: path.to_string(), message: m };
        let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
        if parts.iter().any(|p| p.is_empty() || p.len() > 255 || *p == "." || *p == "..") {
            return Err(bad("names must be 1 to 255 bytes, not `.` or `..`".into()));
        }
        if dims.is_empty() || dims.len() > 32 {
            return Err(bad(format!("rank {} (use 1 to 32 dimensions)", dims.len())));
        }
        let elements = dims.iter().try_fold(1u64, |a, d| a.checked_mul(*d));
        if elements.and_then(|e| e.checked_mul(dtype.size() as u64)) != Some(data.len() as u64) {
            return Err(bad(format!("{} bytes for dims {dims:?} of {dtype:?}", data.len())));
        }
        let (name, groups) = parts.split_last().ok_or_else(|| bad("empty path".into()))?;
        let mut g = &mut self.root;
        for p in groups {
            if g.datasets.contains_key(*p) {
                return Err(bad(format!("{p} is a dataset, not a group")));
            }
            g = g.groups.entry((*p).to_string()).or_default();
        }
        if g.datasets.contains_key(*name) || g.groups.contains_key(*name) {
            return Err(bad("already exists".into()));
        }
        g.datasets.insert((*name).to_string(), Dataset { dtype, dims: dims.to_vec(), data });
        Ok(())
    }

    pub fn f32(&mut self, path: &str, dims: &[u64], values: &[f32]) -> Result<(), Hdf5Error> {
        self.dataset(path, Dtype::F32, dims, values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    pub fn f64(&mut self, path: &str, dims: &[u64], values: &[f64]) -> Result<(), Hdf5Error> {
        self.dataset(path, Dtype::F64, dims, values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    pub fn i64(&mut self, path: &str, dims: &[u64], values: &[i64]) -> Result<(), Hdf5Error> {
        self.dataset(path, Dtype::I64, dims, values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    /// Writes the whole file to `out`: the metadata assembled in memory, then each dataset's data
    /// straight from its buffer (no copy of the data).
    fn write_to(&self, out: &mut impl Write) -> std::io::Result<()> {
        // Pass 1: header sizes (they do not depend on addresses), so every address is known.
        let mut headers = Vec::new();
        collect(&self.root, &mut headers);
        let mut at = SUPERBLOCK_LEN;
        let mut header_addr = Vec::with_capacity(headers.len());
        for h in &headers {
            header_addr.push(at);
            at += header_len(h) as u64;
        }
        let mut data_addr = Vec::with_capacity(headers.len());
        for h in &headers {
            if let Node::Dataset(d) = h {
                at = at.next_multiple_of(8);
                data_addr.push(Some(at));
                at += d.data.len() as u64;
            } else {
                data_addr.push(None);
            }
        }
        let eof = at;
        // Pass 2: the superblock and every object header, then the data.
        let mut meta = Vec::new();
        meta.extend_from_slice(b"\x89HDF\r\n\x1a\n");
        meta.extend_from_slice(&[2, 8, 8, 0]);
        meta.extend_from_slice(&0u64.to_le_bytes());
        meta.extend_from_slice(&UNDEF.to_le_bytes());
        meta.extend_from_slice(&eof.to_le_bytes());
        meta.extend_from_slice(&header_addr[0].to_le_bytes());
        let sum = lookup3(&meta, 0);
        meta.extend_from_slice(&sum.to_le_bytes());
        for (k, h) in headers.iter().enumerate() {
            debug_assert_eq!(meta.len() as u64, header_addr[k]);
            let messages = match h {
                Node::Group(g) => {
                    // Headers are in `collect`'s order: a group, then its subgroups' subtrees,
                    // then its datasets.
                    let mut links = Vec::new();
                    let mut idx = k + 1;
                    for (name, sub) in &g.groups {
                        links.push(link_message(name, header_addr[idx]));
                        idx += subtree_len(sub);
                    }
                    for name in g.datasets.keys() {
                        links.push(link_message(name, header_addr[idx]));
                        idx += 1;
                    }
                    group_messages(links)
                }
                Node::Dataset(d) => dataset_messages(d, data_addr[k].unwrap_or(UNDEF)),
            };
            meta.extend_from_slice(&object_header(&messages));
        }
        out.write_all(&meta)?;
        let mut written = meta.len() as u64;
        for (h, a) in headers.iter().zip(&data_addr) {
            if let (Node::Dataset(d), Some(a)) = (h, a) {
                out.write_all(&[0u8; 8][..(*a - written) as usize])?;
                out.write_all(&d.data)?;
                written = *a + d.data.len() as u64;
            }
        }
        debug_assert_eq!(written, eof);
        Ok(())
    }

    /// Writes the file atomically (a temporary file beside it, persisted by rename).
    pub fn write(&self, path: &Path) -> Result<(), Hdf5Error> {
        h2r_types::fsutil::write_atomic_with(path, |mut w| self.write_to(&mut w))
            .map_err(|e| Hdf5Error::Io { path: path.into(), message: e.to_string() })
    }
}

/// Checks that `path` is a complete HDF5 file of this writer's format: the superblock's checksum
/// holds and the file is as long as the end-of-file address it records (a truncated file is not).
pub fn check_complete(path: &Path) -> Result<(), Hdf5Error> {
    let bad = |m: String| Hdf5Error::Io { path: path.into(), message: m };
    let mut f = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    let len = f.metadata().map_err(|e| bad(e.to_string()))?.len();
    let mut sb = [0u8; SUPERBLOCK_LEN as usize];
    std::io::Read::read_exact(&mut f, &mut sb).map_err(|_| bad("not an HDF5 file (too short)".into()))?;
    if &sb[..8] != b"\x89HDF\r\n\x1a\n" || sb[8] != 2 {
        return Err(bad("not an HDF5 file with a version-2 superblock".into()));
    }
    let word = |at: usize| u32::from_le_bytes([sb[at], sb[at + 1], sb[at + 2], sb[at + 3]]);
    if lookup3(&sb[..44], 0) != word(44) {
        return Err(bad("HDF5 superblock checksum mismatch".into()));
    }
    let mut e = [0u8; 8];
    e.copy_from_slice(&sb[28..36]);
    let eof = u64::from_le_bytes(e);
    if eof != len {
        return Err(bad(format!("HDF5 file is {len} bytes, its superblock says {eof} (truncated?)")));
    }
    Ok(())
}

enum Node<'a> {
    Group(&'a Group),
    Dataset(&'a Dataset),
}

fn collect<'a>(g: &'a Group, out: &mut Vec<Node<'a>>) {
    out.push(Node::Group(g));
    for sub in g.groups.values() {
        collect(sub, out);
    }
    for d in g.datasets.values() {
        out.push(Node::Dataset(d));
    }
}

fn subtree_len(g: &Group) -> usize {
    1 + g.groups.values().map(subtree_len).sum::<usize>() + g.datasets.len()
}

fn header_len(n: &Node<'_>) -> usize {
    let messages = match n {
        Node::Group(g) => {
            let names = g.groups.keys().chain(g.datasets.keys());
            group_messages(names.map(|name| link_message(name, 0)).collect())
        }
        Node::Dataset(d) => dataset_messages(d, 0),
    };
    object_header(&messages).len()
}

/// A message: (type, body).
type Message = (u8, Vec<u8>);

fn link_message(name: &str, addr: u64) -> Message {
    // Version 1; flags 0: a hard link with a one-byte name length.
    let mut m = vec![1, 0, name.len() as u8];
    m.extend_from_slice(name.as_bytes());
    m.extend_from_slice(&addr.to_le_bytes());
    (0x06, m)
}

fn group_messages(links: Vec<Message>) -> Vec<Message> {
    // Link info (no creation order; compact storage: no fractal heap, no name index) and group info.
    let mut linfo = vec![0, 0];
    linfo.extend_from_slice(&UNDEF.to_le_bytes());
    linfo.extend_from_slice(&UNDEF.to_le_bytes());
    let mut out = vec![(0x02, linfo), (0x0A, vec![0, 0])];
    out.extend(links);
    out
}

fn dataset_messages(d: &Dataset, data_addr: u64) -> Vec<Message> {
    // Dataspace version 2, simple.
    let mut space = vec![2, d.dims.len() as u8, 0, 1];
    for n in &d.dims {
        space.extend_from_slice(&n.to_le_bytes());
    }
    // Fill value version 3: allocated early, written if set, none defined.
    let fill = vec![3, 0x09];
    // Layout version 3, contiguous.
    let mut layout = vec![3, 1];
    layout.extend_from_slice(&data_addr.to_le_bytes());
    layout.extend_from_slice(&(d.data.len() as u64).to_le_bytes());
    vec![(0x01, space), (0x03, d.dtype.message()), (0x05, fill), (0x08, layout)]
}

/// A version-2 object header holding `messages` in one chunk, with its checksum.
fn object_header(messages: &[Message]) -> Vec<u8> {
    let body: usize = messages.iter().map(|(_, m)| 4 + m.len()).sum();
    let mut h = Vec::with_capacity(body + 14);
    h.extend_from_slice(b"OHDR");
    // Version 2; flags: the size of chunk 0 is a 4-byte field; no times, no attribute phase change.
    h.extend_from_slice(&[2, 0x02]);
    h.extend_from_slice(&(body as u32).to_le_bytes());
    for (kind, m) in messages {
        h.push(*kind);
        h.extend_from_slice(&(m.len() as u16).to_le_bytes());
        // Flags: the datatype is constant.
        h.push(u8::from(*kind == 0x03));
        h.extend_from_slice(m);
    }
    let sum = lookup3(&h, 0);
    h.extend_from_slice(&sum.to_le_bytes());
    h
}

/// Bob Jenkins' lookup3 `hashlittle`, the checksum of HDF5's metadata.
#[must_use]
pub fn lookup3(key: &[u8], initval: u32) -> u32 {
    let rot = |x: u32, k: u32| x.rotate_left(k);
    let mut a = 0xdead_beef_u32.wrapping_add(key.len() as u32).wrapping_add(initval);
    let (mut b, mut c) = (a, a);
    let word = |s: &[u8]| {
        let mut w = 0u32;
        for (i, byte) in s.iter().enumerate() {
            w = w.wrapping_add(u32::from(*byte) << (8 * i));
        }
        w
    };
    let mut k = key;
    while k.len() > 12 {
        a = a.wrapping_add(word(&k[0..4]));
        b = b.wrapping_add(word(&k[4..8]));
        c = c.wrapping_add(word(&k[8..12]));
        // mix
        a = a.wrapping_sub(c);
        a ^= rot(c, 4);
        c = c.wrapping_add(b);
        b = b.wrapping_sub(a);
        b ^= rot(a, 6);
        a = a.wrapping_add(c);
        c = c.wrapping_sub(b);
        c ^= rot(b, 8);
        b = b.wrapping_add(a);
        a = a.wrapping_sub(c);
        a ^= rot(c, 16);
        c = c.wrapping_add(b);
        b = b.wrapping_sub(a);
        b ^= rot(a, 19);
        a = a.wrapping_add(c);
        c = c.wrapping_sub(b);
        c ^= rot(b, 4);
        b = b.wrapping_add(a);
        k = &k[12..];
    }
    if k.is_empty() {
        return c;
    }
    a = a.wrapping_add(word(&k[..k.len().min(4)]));
    if k.len() > 4 {
        b = b.wrapping_add(word(&k[4..k.len().min(8)]));
    }
    if k.len() > 8 {
        c = c.wrapping_add(word(&k[8..]));
    }
    // final
    c ^= b;
    c = c.wrapping_sub(rot(b, 14));
    a ^= c;
    a = a.wrapping_sub(rot(c, 11));
    b ^= a;
    b = b.wrapping_sub(rot(a, 25));
    c ^= b;
    c = c.wrapping_sub(rot(b, 16));
    a ^= c;
    a = a.wrapping_sub(rot(c, 4));
    b ^= a;
    b = b.wrapping_sub(rot(a, 14));
    c ^= b;
    c = c.wrapping_sub(rot(b, 24));
    c
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn lookup3_matches_the_reference_vectors() {
        // From lookup3.c's driver5().
        assert_eq!(lookup3(b"", 0), 0xdead_beef);
        assert_eq!(lookup3(b"", 0xdead_beef), 0xbd5b_7dde);
        assert_eq!(lookup3(b"Four score and seven years ago", 0), 0x1777_0551);
        assert_eq!(lookup3(b"Four score and seven years ago", 1), 0xcd62_8161);
    }

    #[test]
    fn bad_datasets_are_refused_with_their_path() {
        let mut w = Hdf5Writer::new();
        let e = w.f32("/a", &[2, 3], &[0.0; 5]).unwrap_err().to_string();
        assert!(e.contains("\"/a\"") && e.contains("20 bytes"), "{e}");
        w.f32("/g/x", &[1], &[1.0]).unwrap();
        assert!(w.f32("/g/x", &[1], &[1.0]).unwrap_err().to_string().contains("already exists"));
        assert!(w.f32("/g/x/y", &[1], &[1.0]).unwrap_err().to_string().contains("not a group"));
        assert!(w.f32("/g//y", &[1], &[1.0]).is_err());
    }

    #[test]
    fn a_truncated_file_is_detected() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("e.hdf5");
        let mut w = Hdf5Writer::new();
        w.dataset("/cam/x", Dtype::U8, &[4, 2, 2, 3], vec![7; 48]).unwrap();
        w.write(&p).unwrap();
        check_complete(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
        assert!(check_complete(&p).unwrap_err().to_string().contains("truncated"));
    }
}
