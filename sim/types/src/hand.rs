//! The 21 hand keypoints in the usual hand-tracking order: 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip;
//! index 5 MCP, 6 PIP, 7 DIP, 8 tip; middle 9–12; ring 13–16; pinky 17–20.

pub const NUM_KEYPOINTS: usize = 21;
/// The keypoint the teleop tracks (index finger MCP).
pub const INDEX_MCP: usize = 5;
pub const THUMB_TIP: usize = 4;
pub const INDEX_TIP: usize = 8;

pub const KEYPOINT_NAMES: [&str; NUM_KEYPOINTS] = [
    "wrist",
    "thumb_cmc",
    "thumb_mcp",
    "thumb_ip",
    "thumb_tip",
    "index_mcp",
    "index_pip",
    "index_dip",
    "index_tip",
    "middle_mcp",
    "middle_pip",
    "middle_dip",
    "middle_tip",
    "ring_mcp",
    "ring_pip",
    "ring_dip",
    "ring_tip",
    "pinky_mcp",
    "pinky_pip",
    "pinky_dip",
    "pinky_tip",
];
