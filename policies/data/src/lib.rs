//! h2r-data: paired datasets on disk, apart from the simulator that makes them.
//!
//! - [`dataset`]: the LeRobot v3.0 writer and reader (parquet frames, episode records, tasks,
//!   statistics, the human and robot videos), one commit per episode;
//! - [`hdf5`]: a small HDF5 1.8 writer (groups, contiguous n-d datasets, lookup3 checksums) for the
//!   Human2Robot authors' per-episode layout. It is our own so that the files are byte-reproducible
//!   and the build needs no C library; files are raw (no chunking or compression);
//! - [`video`]: H.264 MP4s decoded to RGB frames (our own MP4 reader, OpenH264's decoder), for
//!   training on the datasets' videos;
//! - [`frames`]: an episode's two videos as training frames at the network's size (area
//!   resizing), cached on disk.

#![forbid(unsafe_code)]

pub mod dataset;
pub mod frames;
pub mod hdf5;
pub mod video;
